"""``summary.json``, the tracking report's result of one closed-loop run, as one typed record.

Written by :mod:`cosim.paper.tracking_report` (:meth:`Summary.write`), read by :mod:`cosim.paper.table2`,
:mod:`cosim.tools.sweep` and whoever else tabulates runs (:meth:`Summary.read`). The meaning of each
number (windows, the reference the errors are judged against, what counts as a violation) is in
:mod:`cosim.paper.tracking_report`. Light on purpose (no numpy): sweep workers read summaries.

The JSON document has exactly the fields of :class:`Summary`, in that order; nested records are
objects, position and error triples are lists, an unknown value is null.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from cosim.core.errors import ConfigError, CosimError
from plant_models.params import MOTOR_NAMES, THETA_MAX_RAD

SUMMARY_JSON = "summary.json"
#: How long the robot takes to leave its start state (s): the planned torque is also judged from
#: then on (``tau_model_settled_max_mNm``). The robot starts at rest in the inverse-kinematics
#: posture of P_d(0), where the networks predict up to 0.565 mN·m on the wrist; with the paper's
#: weights a 0.5 mN·m test at 10 rad/s needs 8 steps to bring the plan inside its bound.
START_TRANSIENT_S = 0.1


class SummaryError(CosimError):
    """A summary.json that is not one: not JSON, or a key missing or unknown (the file and key named)."""


@dataclass(frozen=True, kw_only=True)
class TrackingBounds:
    """The hard bounds a run is judged against (symmetric: |x| <= bound).

    Attributes:
        tau_max_mnm: torque bound, all six motors, mN·m.
        theta_dot_max_rad_s: velocity bound, all five motors, rad/s.
        theta_ddot_max_rad_s2: acceleration bound, all five motors, rad/s².
        theta_max_rad: position bounds, five motors (MOTOR_NAMES order), rad.
    """

    tau_max_mnm: float
    theta_dot_max_rad_s: float
    theta_ddot_max_rad_s2: float
    theta_max_rad: tuple[float, ...] = THETA_MAX_RAD

    def __post_init__(self) -> None:
        for name in ("tau_max_mnm", "theta_dot_max_rad_s", "theta_ddot_max_rad_s2"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value)
                                               and value > 0):
                raise ConfigError(f"TrackingBounds.{name}: expected a positive finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        theta = tuple(float(v) for v in self.theta_max_rad)
        if len(theta) != len(MOTOR_NAMES) or not all(math.isfinite(v) and v > 0 for v in theta):
            raise ConfigError(f"TrackingBounds.theta_max_rad: expected {len(MOTOR_NAMES)} positive finite "
                              f"numbers, got {self.theta_max_rad!r}")
        object.__setattr__(self, "theta_max_rad", theta)

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["theta_max_rad"] = list(self.theta_max_rad)
        return d


@dataclass(frozen=True, kw_only=True)
class Violations:
    """Steps whose commanded theta, theta_dot, theta_ddot (hard bounds: must be 0) or measured
    torque break a bound, and the largest measured torque above its bound (mN·m, >= 0)."""

    theta: int | None
    theta_dot: int | None
    theta_ddot: int | None
    tau: int | None
    tau_excess_max_mNm: float | None


@dataclass(frozen=True, kw_only=True)
class MeasuredViolations:
    """Steps whose measured theta, theta_dot, theta_ddot break a bound (reported as they are)."""

    theta: int | None
    theta_dot: int | None
    theta_ddot: int | None


@dataclass(frozen=True, kw_only=True)
class SolveTimes:
    """The controller's solve time per step, ms."""

    median: float | None
    p99: float | None
    max: float | None


#: A per-axis triple (x, y, z) of largest |error|, mm; an axis without data is None.
AxisTriple = tuple[float | None, float | None, float | None]


@dataclass(frozen=True, kw_only=True)
class Summary:
    """One run's summary (see :mod:`cosim.paper.tracking_report` for each window and reference).

    test, T_s (s), s_ref: the set-up as given (None: not a paper test / not known). title: what
    the report and its plots call the run (``test N`` for the paper's, else the system's name).
    T_act_s: when xi first reached 1 (None: never); xi_end: xi at the last logged step (None
    without a step). err_max_mm, err_row_max_mm, err_true_max_mm: largest |error|
    per axis. tau_abs_max_mNm (measured), tau_model_abs_max_mNm (planned, linearized networks),
    tau_model_settled_max_mNm (planned, from t = START_TRANSIENT_S on: the robot has left its start state),
    s_mean, lin_err_max_mNm. violations, violations_measured, solve_ms: see their types.
    fallback_steps: fallback count at the end; steps: logged steps; motion_steps: steps up to
    T_act (all if never). status: ``completed`` or ``incomplete``; run_status: the master's.
    bounds: what the run was judged against.
    """

    test: int | None
    title: str | None
    T_s: float | None
    s_ref: float | None
    T_act_s: float | None
    xi_end: float | None
    err_max_mm: AxisTriple | None
    err_row_max_mm: AxisTriple | None
    err_true_max_mm: AxisTriple | None
    tau_abs_max_mNm: float | None
    tau_model_abs_max_mNm: float | None
    tau_model_settled_max_mNm: float | None
    s_mean: float | None
    lin_err_max_mNm: float | None
    violations: Violations
    violations_measured: MeasuredViolations
    solve_ms: SolveTimes | None
    fallback_steps: int | None
    steps: int
    motion_steps: int
    status: str
    run_status: str
    bounds: TrackingBounds

    @property
    def completed(self) -> bool:
        return self.status == "completed"

    def line(self) -> str:
        """The summary in one line for a person: T_act (or how far xi got), the largest error per
        axis in mm, s̄, the hard-bound violations in words, the measured torque above its bound."""
        name = f" of {self.title}" if self.title else ""
        if self.T_act_s is not None:
            reached = f"T_act = {self.T_act_s:.2f} s"
        else:
            reached = "T_act not reached" + (f" (xi = {self.xi_end:.2f})" if self.xi_end is not None else "")
        parts = [reached]
        if self.err_max_mm is not None:
            parts.append("largest error x/y/z = " + " / ".join(_mm(e) for e in self.err_max_mm) + " mm")
        if self.s_mean is not None:
            parts.append(f"s mean = {self.s_mean:.2f}")
        parts += [_hard_bound_words(self.violations), *_torque_words(self.violations, self.bounds)]
        return f"tracking report ({self.status}){name}: " + ", ".join(parts)

    def to_dict(self) -> dict[str, Any]:
        """The JSON document (plain dicts, lists, numbers, strings, None), keys in field order."""
        doc: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, TrackingBounds):
                value = value.as_dict()
            elif dataclasses.is_dataclass(value):
                value = dataclasses.asdict(value)
            elif isinstance(value, tuple):
                value = list(value)
            doc[f.name] = value
        return doc

    def to_json(self) -> str:
        """The text of summary.json."""
        return json.dumps(self.to_dict(), indent=2, allow_nan=False) + "\n"

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any], *, source: str = "summary") -> Summary:
        """The summary of a document as :meth:`to_dict` gives it.

        Raises:
            SummaryError: not a mapping, a key missing or unknown (here or in a nested record).
            ConfigError: the bounds are not valid bounds.
        """
        if isinstance(doc, Mapping):  # a summary.json written before these keys existed reads with None
            doc = {**dict.fromkeys(_ADDED_KEYS), **doc}
        fields = _checked(cls, doc, source)
        nested = {"violations": Violations, "violations_measured": MeasuredViolations, "solve_ms": SolveTimes}
        for name, kind in nested.items():
            if name == "solve_ms" and fields[name] is None:  # no solve time logged
                continue
            fields[name] = kind(**_checked(kind, fields[name], f"{source}: {name}"))
        for name in ("err_max_mm", "err_row_max_mm", "err_true_max_mm"):
            if fields[name] is not None:
                fields[name] = tuple(fields[name])
        fields["bounds"] = TrackingBounds(**_checked(TrackingBounds, fields["bounds"], f"{source}: bounds"))
        return cls(**fields)

    @classmethod
    def from_json(cls, text: str, *, source: str = "summary") -> Summary:
        """The summary in the text of a summary.json. Raises SummaryError (also for text that is not JSON)."""
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise SummaryError(f"{source}: not JSON ({exc})") from None
        return cls.from_dict(doc, source=source)

    @classmethod
    def read(cls, path: Path) -> Summary:
        """The summary in the file ``path``. Raises OSError, SummaryError, ConfigError."""
        path = Path(path)
        return cls.from_json(path.read_text(), source=str(path))

    def write(self, path: Path) -> Path:
        path = Path(path)
        path.write_text(self.to_json())
        return path


#: Keys added to summary.json after its first release: an older file without them still loads.
_ADDED_KEYS = ("title", "xi_end", "tau_model_settled_max_mNm")


def _mm(value: float | None) -> str:
    return "–" if value is None else f"{value:.2f}"


def _steps(n: int) -> str:
    return f"{n} step{'' if n == 1 else 's'}"


def _hard_bound_words(v: Violations) -> str:
    """``0 hard-bound violations``, or which commanded quantity broke its bound in how many steps."""
    counts = {"theta": v.theta, "theta_dot": v.theta_dot, "theta_ddot": v.theta_ddot}
    if any(n is None for n in counts.values()):
        unchecked = [k for k, n in counts.items() if n is None]
        return f"hard bounds of {', '.join(unchecked)} not checked (no commanded values logged)"
    broken = [f"{k} in {_steps(n)}" for k, n in counts.items() if n]
    return "hard-bound violations: " + ", ".join(broken) if broken else "0 hard-bound violations"


def _torque_words(v: Violations, bounds: TrackingBounds) -> list[str]:
    """The measured torque above tau_max (the softened bound), if it ever was; else nothing."""
    if not v.tau:
        return []
    excess = f" (at most {v.tau_excess_max_mNm:.3f} mN·m over)" if v.tau_excess_max_mNm is not None else ""
    return [f"measured torque above {bounds.tau_max_mnm:g} mN·m in {_steps(v.tau)}{excess}"]


def _checked(kind: type, doc: Any, source: str) -> dict[str, Any]:
    """``doc`` as the keyword arguments of the dataclass ``kind``: exactly its fields."""
    if not isinstance(doc, Mapping):
        raise SummaryError(f"{source}: expected an object, got {doc!r}")
    names = [f.name for f in dataclasses.fields(kind)]
    missing = [n for n in names if n not in doc]
    unknown = [k for k in doc if k not in names]
    if missing or unknown:
        raise SummaryError(f"{source}: " + "; ".join(
            ([f"missing key(s) {missing}"] if missing else []) + ([f"unknown key(s) {unknown}"] if unknown else [])))
    return dict(doc)
