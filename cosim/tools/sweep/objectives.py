"""What a tuning trial is judged by: its runs of the paper's tests against the targets.

A trial runs every system of the ``[tune]`` sweep once; each must be a Table II test
(``[report] test = N``). Per test the targets (:class:`PaperTarget`) are the paper's largest
error per axis, ``max(the paper's T_act, T_min)`` (T_min: the least time the robot needs for the
path, :func:`cosim.paper.time_optimal.paper_test_min_time`; our roll bound puts the paper's T_act
out of reach on tests 6 and 7) and a cap on the networks' torque above the bound.

The networks' torque is judged in two windows, because the robot starts at rest in the
inverse-kinematics posture of P_d(0), where the networks predict 0.565 mN·m on the wrist: a
0.5 mN·m test starts 0.065 above its bound, and its first planned step is above it whatever the
weights (0.556 mN·m at 10 rad/s; about 0.50 at test 3's 100 rad/s, where the robot leaves the
start faster). With the paper's weights the plan is inside the bound after 8 steps at 10 rad/s.
From t = START_TRANSIENT_S (0.1 s) on, the
planned torque may exceed the bound by no more than the paper's excess (``|τ|max - τ_M`` of its
table, or 0): the target. Over the whole run, including the first steps, it may not rise
above the larger of that and the start state's own torque: leaving the start state must not make
it worse.

Two objectives, both minimized and both 1 at the target (:func:`evaluate`): the largest error
ratio (error / the paper's, over axes and tests) and the largest time ratio (T_act / its target).
Two constraints, feasible when <= 0: the count of hard-bound violations (commanded θ, θ̇, θ̈)
over all tests, and the largest planned torque above its cap (mN·m, the worse window). A trial with a failed run,
or one that never reached the path's end, has no objectives.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from cosim.core.errors import ConfigError
from cosim.core.toml_file import read_toml
from cosim.paper.scenarios import paper_test
from cosim.paper.summary import START_TRANSIENT_S
from cosim.paper.time_optimal import paper_test_min_time
from cosim.tools.sweep.errors import SweepConfigError
from cosim.tools.sweep.tasks import TaskResult
from plant_models.params import MOTOR_NAMES


@dataclass(frozen=True, kw_only=True)
class PaperTarget:
    """The targets of one paper test (mm, s, mN·m)."""

    test: int
    err_mm: tuple[float, float, float]
    T_act_paper_s: float
    T_min_s: float
    tau_bound_mNm: float
    tau_excess_paper_mNm: float
    tau_start_mNm: float

    @property
    def T_act_target_s(self) -> float:
        return max(self.T_act_paper_s, self.T_min_s)

    @property
    def tau_cap_settled_mNm(self) -> float:
        """The most the planned |torque| may reach from t = START_TRANSIENT_S on: the bound plus the paper's excess."""
        return self.tau_bound_mNm + self.tau_excess_paper_mNm

    @property
    def tau_cap_start_mNm(self) -> float:
        """The most it may reach over the whole run: the settled cap, or the start state's torque if higher."""
        return max(self.tau_cap_settled_mNm, self.tau_start_mNm)


def _start_posture(doc: Mapping[str, Any], system: Path) -> np.ndarray:
    """The motor positions a system's plant starts at, by the system loader's rule
    (cosim.core.start_posture): a plant given no ``theta0_*`` starts at the controller's path at
    xi = 0; one given some starts at those, its own default (0) for the rest."""
    from plant_models.paths.reach import start_posture
    from plant_models.paths.spec import build_path, spec_from_parameters

    components = doc.get("components", {})
    plant = components.get("plant", {}).get("parameters", {})
    given = [plant.get(f"theta0_{m}") for m in MOTOR_NAMES]
    if any(v is not None for v in given):
        return np.array([float(v) if v is not None else 0.0 for v in given])
    path_params = dict(components.get("controller", {}).get("parameters", {}))
    if path_params.get("path_file"):  # relative to the system file, as the loader takes it
        path_params["path_file"] = str((Path(system).parent / path_params["path_file"]).resolve())
    return np.asarray(start_posture(build_path(spec_from_parameters(path_params))), float)


def _start_torque(doc: Mapping[str, Any], system: Path) -> float:
    """The networks' largest |torque| (mN·m) at the system's start state (at rest)."""
    from fmu_controller.torque_model import TorqueModel, default_model_path

    tau = TorqueModel.load(default_model_path()).evaluate(_start_posture(doc, system), np.zeros(len(MOTOR_NAMES)))
    return float(np.max(np.abs(tau)))


def paper_target(system: Path) -> PaperTarget:
    """The targets of the paper test ``system`` runs; SweepConfigError if it runs none."""
    doc = read_toml(Path(system), "system file", SweepConfigError)
    test = doc.get("report", {}).get("test")
    try:
        paper = paper_test(test)
    except ConfigError as exc:
        raise SweepConfigError(f"{system}: [report] test: expected a Table II test number (a [tune] sweep "
                               f"judges every run against the paper), got {test!r}") from exc
    return PaperTarget(test=paper.test, err_mm=(paper.err_x_max_mm, paper.err_y_max_mm, paper.err_z_max_mm),
                      T_act_paper_s=paper.T_act_s,
                      T_min_s=paper_test_min_time(paper.vel_bound_rad_s, paper.acc_bound_rad_s2),
                      tau_bound_mNm=paper.tau_bound_mNm,
                      tau_excess_paper_mNm=max(paper.tau_abs_max_mNm - paper.tau_bound_mNm, 0.0),
                      tau_start_mNm=_start_torque(doc, Path(system)))


@dataclass(frozen=True, kw_only=True)
class Evaluation:
    """A trial's verdict: ``objectives`` (error ratio, time ratio) and ``constraints``
    (violations, torque excess over its cap), None when a run failed (``reason`` says which);
    ``per_test``: {system stem: the numbers of its run}."""

    objectives: tuple[float, float] | None
    constraints: tuple[float, float] | None
    reason: str
    per_test: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)

    @property
    def feasible(self) -> bool:
        return self.constraints is not None and all(c <= 0.0 for c in self.constraints)


def _test_numbers(result: TaskResult, target: PaperTarget) -> dict[str, Any] | str:
    """One run's numbers against its target, or why it cannot be judged."""
    s = result.summary
    if not result.completed or s is None:
        return result.status
    if s.T_act_s is None or s.err_max_mm is None or any(e is None for e in s.err_max_mm):
        return "the path's end was never reached"
    v = s.violations
    hard = [v.theta, v.theta_dot, v.theta_ddot]
    whole, settled = s.tau_model_abs_max_mNm, s.tau_model_settled_max_mNm
    # the torque constraint: how far the worse of the two windows lies above its cap (module docstring)
    over = max((whole if whole is not None else np.inf) - target.tau_cap_start_mNm,
               (settled if settled is not None else np.inf) - target.tau_cap_settled_mNm)
    return {"test": target.test, "err_mm": list(s.err_max_mm), "T_act_s": s.T_act_s, "s_mean": s.s_mean,
            "err_ratio": max(e / p for e, p in zip(s.err_max_mm, target.err_mm)),
            "time_ratio": s.T_act_s / target.T_act_target_s, "T_act_target_s": target.T_act_target_s,
            "violations": sum(h if h is not None else 1 for h in hard),
            "tau_model_abs_max_mNm": whole, "tau_model_settled_max_mNm": settled,
            "tau_cap_start_mNm": target.tau_cap_start_mNm, "tau_cap_settled_mNm": target.tau_cap_settled_mNm,
            "tau_over_cap_mNm": over, "tau_measured_excess_mNm": v.tau_excess_max_mNm}


def evaluate(results: Sequence[TaskResult], targets: Mapping[str, PaperTarget]) -> Evaluation:
    """The verdict on one trial's runs (one per system, keyed by the system's stem in ``targets``)."""
    per_test: dict[str, Mapping[str, Any]] = {}
    reasons = []
    for r in results:
        numbers = _test_numbers(r, targets[r.system.stem])
        if isinstance(numbers, str):
            reasons.append(f"{r.system.stem}: {numbers}")
        else:
            per_test[r.system.stem] = numbers
    if reasons:
        return Evaluation(objectives=None, constraints=None, reason="; ".join(reasons), per_test=per_test)
    rows = per_test.values()
    objectives = (max(r["err_ratio"] for r in rows), max(r["time_ratio"] for r in rows))
    constraints = (float(sum(r["violations"] for r in rows)),
                   max(r["tau_over_cap_mNm"] for r in rows))
    broken = [f"{k}: {r['violations']} hard-bound violations" for k, r in per_test.items() if r["violations"]]
    broken += [f"{k}: the networks' torque {r['tau_over_cap_mNm']:.3g} mN.m above its cap (at most "
               f"{_fmt(r['tau_model_settled_max_mNm'])} from t = {START_TRANSIENT_S:g} s on against "
               f"{r['tau_cap_settled_mNm']:.3g}, {_fmt(r['tau_model_abs_max_mNm'])} over the run against "
               f"{r['tau_cap_start_mNm']:.3g})" for k, r in per_test.items() if r["tau_over_cap_mNm"] > 0.0]
    return Evaluation(objectives=objectives, constraints=constraints, reason="; ".join(broken), per_test=per_test)


def _fmt(x: float | None) -> str:
    return "none" if x is None else f"{x:.4g}"


def pareto_front(points: Sequence[tuple[float, float]]) -> list[int]:
    """Indices of the points no other point dominates (<= in both, < in one), both minimized."""
    front = []
    for i, p in enumerate(points):
        dominated = any(q[0] <= p[0] and q[1] <= p[1] and (q[0] < p[0] or q[1] < p[1]) for q in points)
        if not dominated:
            front.append(i)
    return front


def target_distance(objectives: tuple[float, float], time_factor: float) -> float:
    """How far a point is from meeting both targets: max(error ratio, time ratio / time_factor);
    <= 1 meets them."""
    return max(objectives[0], objectives[1] / time_factor)
