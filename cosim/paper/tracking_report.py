"""The tracking report of a closed-loop run: ``summary.json`` and Fig. 5/6-style plots.

Read from the run's ``trajectory.csv`` (columns ``controller.*`` and ``plant.*``; see
:mod:`cosim.core.run_log`), after the run, so a failed or interrupted run still gets a report of
what it logged (marked ``incomplete``).

Row timing (fmu_controller.controller_spec): the row at t_k+1 holds the plant's state measured
at t_k+1 and the controller's ``p_ref`` = P_d(xi_k+1), the point the step's command aimed at.
Errors (``err_max_mm``) judge each measured state against the reference of the plan point it
answers: the controller's ``p_ref_meas`` of the next row (the step that read the measurement;
it follows the plant slot's echo of the plan point applied). In a lock-step loop that is the same
row's ``p_ref``; on a robot that answers a step or more later, or that followed the streamed plan
through a stalled master, it is the reference the robot was actually commanded toward, where the
row pairing would charge the observation delay to the tracking. The row pairing stays in
``err_row_max_mm``. A trajectory without ``p_ref_meas`` (an older controller) uses the row pairing.
Row 0 (after initialization) is no step and enters no figure.

Windows: the errors, ``s_mean`` and ``lin_err_max_mNm`` cover the motion, steps 1 .. k_act where
xi first reaches 1 (every step if it never does); torques, bound violations, solve times and
fallbacks cover every logged step (the same set when the run stops at xi >= 1).

Bounds: a value counts as a violation when |value| > bound·(1 + VIOLATION_RTOL). Commanded /
planned values (theta_cmd, theta_dot_cmd, theta_ddot_cmd) are hard constraints and must give 0;
measured torques (the slack-softened constraint) and the measured motion
(``violations_measured``; theta_ddot by finite differences of the measured velocity over one
step) are reported as they are.
"""

from __future__ import annotations

import csv
import dataclasses
import logging
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from cosim.core.errors import CosimError
from cosim.paper.summary import SUMMARY_JSON, MeasuredViolations, SolveTimes, Summary, TrackingBounds, Violations
from plant_models.kinematics import tip_position_np
from plant_models.params import MOTOR_NAMES, STEP_S, THETA_MAX_RAD, TORQUE_NAMES

log = logging.getLogger(__name__)

#: Relative tolerance above a bound before a value counts as a violation.
VIOLATION_RTOL = 1e-9
#: Controller FMU parameters the bounds come from (names fixed by the controller FMU).
BOUND_PARAMETERS = ("tau_max", "theta_dot_max", "theta_ddot_max") + tuple(f"theta_max_{m}" for m in MOTOR_NAMES)
_HEADER = re.compile(r"^(\S+) \[(.*)\]$")


class ReportError(CosimError):
    """The trajectory cannot be reported on (no such file, no header, a required column missing)."""


@dataclass(frozen=True, kw_only=True)
class Trajectory:
    """A run's log: ``time_s`` (n,) and ``columns`` {``component.variable``: (n,) float}."""

    time_s: np.ndarray
    columns: Mapping[str, np.ndarray]
    units: Mapping[str, str]
    source: Path | None = None
    text: Mapping[str, tuple[str, ...]] = dataclasses.field(default_factory=dict)  # String columns

    @property
    def n_rows(self) -> int:
        return int(self.time_s.shape[0])

    def get(self, name: str) -> np.ndarray | None:
        return self.columns.get(name)

    def stack(self, names: Sequence[str]) -> np.ndarray | None:
        """(n, len(names)) of the named columns, or None if any is missing."""
        cols = [self.columns.get(n) for n in names]
        if any(c is None for c in cols):
            return None
        return np.stack(cols, axis=-1) if cols else None  # type: ignore[arg-type]


def read_trajectory(path: Path) -> Trajectory:
    """Read a ``trajectory.csv``; a truncated last row (a killed run) is dropped.

    Text columns (String outputs such as a supervisor's ``fault_reason``; their first cell, at
    t_0, is not a number) go to :attr:`Trajectory.text`; every other cell must be a number.

    Raises:
        ReportError: no such file, no valid header, or a cell of a numeric column that is no number.
    """
    path = Path(path)
    if not path.is_file():
        raise ReportError(f"trajectory {path} does not exist")
    with path.open(newline="") as f:
        lines = list(csv.reader(f))
    if not lines or not lines[0] or lines[0][0] != "time [s]":
        raise ReportError(f"{path}: expected a header starting with 'time [s]', got {lines[:1]}")
    names, units = [], {}
    for head in lines[0][1:]:
        m = _HEADER.match(head)
        if m is None:
            raise ReportError(f"{path}: header column {head!r}: expected 'component.variable [unit]'")
        names.append(m.group(1))
        units[m.group(1)] = m.group(2)
    width = len(names) + 1
    body = lines[1:]
    if body and len(body[-1]) != width:  # the last row of a killed run may be half written
        log.warning("%s: dropping the incomplete last row %d (%d cells)", path, len(lines), len(body[-1]))
        body = body[:-1]
    for i, row in enumerate(body, start=2):
        if len(row) != width:
            raise ReportError(f"{path}: row {i}: expected {width} cells, got {len(row)}")

    def is_number(cell: str) -> bool:
        try:
            float(cell)
        except ValueError:
            return False
        return True

    text_cols = {j for j in range(1, width) if body and not is_number(body[0][j])}
    numeric = [j for j in range(width) if j not in text_cols]
    rows: list[list[float]] = []
    for i, row in enumerate(body, start=2):
        try:
            rows.append([float(row[j]) for j in numeric])
        except ValueError as exc:
            if i == len(body) + 1:  # a last row cut inside its final cell
                log.warning("%s: dropping the incomplete last row %d (%s)", path, i, exc)
                break
            raise ReportError(f"{path}: row {i}: expected a number in every numeric column ({exc})") from exc
    data = np.array(rows, dtype=float).reshape(len(rows), len(numeric))
    cols = {names[j - 1]: data[:, c].copy() for c, j in enumerate(numeric) if j > 0}
    text = {names[j - 1]: tuple(row[j] for row in body[:len(rows)]) for j in sorted(text_cols)}
    return Trajectory(time_s=data[:, 0].copy(), columns=cols, units=units, source=path, text=text)


# --- bounds from a system ----------------------------------------------------------------------

def _parameter(system: Any, component: str, name: str) -> float | None:
    """A Real parameter of ``component``: the system's value, else the FMU's start value, else None."""
    try:
        comp = system.component(component)
    except KeyError:
        return None
    params = getattr(comp, "parameters", {})
    if name in params:
        return float(params[name])
    var = comp.interface.variables.get(name) if hasattr(comp, "interface") else None
    if var is not None and var.start is not None:
        return float(var.start)
    return None


def bounds_from_system(system: Any, controller: str = "controller") -> TrackingBounds:
    """The bounds a run of ``system`` is judged by: its controller parameters, else FMU defaults.

    Position bounds the controller does not declare fall back to the paper's (plant_models.params).

    Raises:
        ReportError: tau_max, theta_dot_max or theta_ddot_max is set nowhere.
    """
    values = {name: _parameter(system, controller, name) for name in BOUND_PARAMETERS}
    missing = [n for n in ("tau_max", "theta_dot_max", "theta_ddot_max") if values[n] is None]
    if missing:
        raise ReportError(f"{system.path}: component {controller!r} sets no {missing} and its FMU declares "
                          f"no default: the tracking report needs the bounds")
    theta = tuple(values[f"theta_max_{m}"] if values[f"theta_max_{m}"] is not None else default
                  for m, default in zip(MOTOR_NAMES, THETA_MAX_RAD))
    return TrackingBounds(tau_max_mnm=values["tau_max"], theta_dot_max_rad_s=values["theta_dot_max"],
                          theta_ddot_max_rad_s2=values["theta_ddot_max"], theta_max_rad=theta)


# --- the summary -------------------------------------------------------------------------------

def _num(x: Any) -> float | None:
    """A JSON-safe float: None for missing or non-finite values."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _count_beyond(values: np.ndarray | None, bound: np.ndarray | float) -> int | None:
    """Rows of ``values`` (n, m) with some |entry| > bound·(1 + VIOLATION_RTOL) (NaN counts);
    None without data (missing columns or no step), so "0" always means "checked, none"."""
    if values is None or values.shape[0] == 0:
        return None
    over = ~(np.abs(values) <= np.asarray(bound) * (1.0 + VIOLATION_RTOL))
    return int(np.count_nonzero(over.any(axis=-1)))


def _axis_max_mm(err: np.ndarray | None) -> tuple[float | None, float | None, float | None] | None:
    if err is None or err.shape[0] == 0:
        return None
    x, y, z = (_num(np.max(np.abs(err[:, j])) * 1e3) for j in range(3))
    return x, y, z


def _measurement_reference(p_ref: np.ndarray | None, p_meas: np.ndarray | None) -> np.ndarray | None:
    """(rows, 3) the reference each row's measured state is judged against (module docstring):
    ``p_ref_meas`` of the next row; the last row, which no step read, keeps its own ``p_ref``."""
    if p_ref is None or p_meas is None:
        return p_ref
    out = p_ref.copy()
    out[:-1] = p_meas[1:]
    return out


def summary_of(traj: Trajectory, *, bounds: TrackingBounds, test: int | None = None, T_s: float | None = None,
               s_ref: float | None = None, run_status: str = "completed", controller: str = "controller",
               plant: str = "plant", step_s: float = STEP_S) -> Summary:
    """The :class:`cosim.paper.summary.Summary` of a closed-loop trajectory (see the module docstring).

    test, T_s, s_ref: the set-up, as given. err_max_mm is judged against the reference the
    measurement answers, err_row_max_mm against the same row's p_ref. A metric whose columns are
    missing (or that has no step to cover) is None.

    Raises:
        ReportError: the trajectory lacks the controller's ``xi`` column.
    """
    c = lambda v: f"{controller}.{v}"  # noqa: E731
    p = lambda v: f"{plant}.{v}"  # noqa: E731
    xi = traj.get(c("xi"))
    if xi is None:
        raise ReportError(f"{traj.source}: no column {c('xi')!r}: not a closed-loop trajectory")
    n = traj.n_rows
    steps = max(n - 1, 0)
    reached = np.nonzero(xi[1:] >= 1.0)[0]
    k_act = int(reached[0]) + 1 if reached.size else None
    motion = slice(1, (k_act + 1) if k_act is not None else n)
    every = slice(1, n)

    theta = traj.stack([p(f"theta_{m}") for m in MOTOR_NAMES])
    theta_dot = traj.stack([p(f"theta_dot_{m}") for m in MOTOR_NAMES])
    tau = traj.stack([p(f"tau_{m}") for m in TORQUE_NAMES])
    p_ref = traj.stack([c(f"p_ref_{a}") for a in "xyz"])
    tip = traj.stack([p(f"tip_{a}") for a in "xyz"])
    cmd = {key: traj.stack([c(f"{key}_cmd_{m}") for m in MOTOR_NAMES]) for key in ("theta", "theta_dot", "theta_ddot")}

    p_meas = traj.stack([c(f"p_ref_meas_{a}") for a in "xyz"])
    judged = _measurement_reference(p_ref, p_meas)
    err_row = (tip_position_np(theta[motion]) - p_ref[motion]) if theta is not None and p_ref is not None else None
    err = (tip_position_np(theta[motion]) - judged[motion]) if theta is not None and judged is not None else None
    err_true = (tip[motion] - judged[motion]) if tip is not None and judged is not None else None

    theta_max = np.asarray(bounds.theta_max_rad)
    tau_steps = tau[every] if tau is not None else None
    tau_abs = float(np.max(np.abs(tau_steps))) if tau_steps is not None and tau_steps.size else None
    # The torque the controller planned with (the linearized networks): what the MPC itself held,
    # beside the measured torque, which adds model error and sensor noise.
    tau_pred = traj.stack([c(f"tau_pred_{m}") for m in TORQUE_NAMES])
    tau_pred_steps = tau_pred[every] if tau_pred is not None else None
    tau_model_abs = (float(np.max(np.abs(tau_pred_steps)))
                     if tau_pred_steps is not None and tau_pred_steps.size else None)
    sel = lambda a: a[every] if a is not None else None  # noqa: E731
    violations = Violations(
        theta=_count_beyond(sel(cmd["theta"]), theta_max),
        theta_dot=_count_beyond(sel(cmd["theta_dot"]), bounds.theta_dot_max_rad_s),
        theta_ddot=_count_beyond(sel(cmd["theta_ddot"]), bounds.theta_ddot_max_rad_s2),
        tau=_count_beyond(tau_steps, bounds.tau_max_mnm),
        tau_excess_max_mNm=(_num(max(tau_abs - bounds.tau_max_mnm, 0.0)) if tau_abs is not None else None),
    )
    acc_measured = np.diff(theta_dot, axis=0) / step_s if theta_dot is not None else None  # row k+1 - row k
    measured = MeasuredViolations(
        theta=_count_beyond(sel(theta), theta_max),
        theta_dot=_count_beyond(sel(theta_dot), bounds.theta_dot_max_rad_s),
        theta_ddot=_count_beyond(acc_measured, bounds.theta_ddot_max_rad_s2),
    )

    def window_stat(name: str, fn: Any, where: slice) -> float | None:
        col = traj.get(c(name))
        if col is None or col[where].size == 0:
            return None
        return _num(fn(col[where]))

    solve = traj.get(c("solve_time"))
    solve_ms = None
    if solve is not None and solve[every].size:
        s = solve[every]
        solve_ms = SolveTimes(median=_num(np.median(s)), p99=_num(np.percentile(s, 99)), max=_num(np.max(s)))
    fallback = traj.get(c("fallback_count"))
    completed = run_status == "completed" and k_act is not None
    return Summary(
        test=test,
        T_s=_num(T_s),
        s_ref=_num(s_ref),
        T_act_s=_num(traj.time_s[k_act]) if k_act is not None else None,
        err_max_mm=_axis_max_mm(err),
        err_row_max_mm=_axis_max_mm(err_row),
        err_true_max_mm=_axis_max_mm(err_true),
        tau_abs_max_mNm=_num(tau_abs),
        tau_model_abs_max_mNm=_num(tau_model_abs),
        s_mean=window_stat("s", np.mean, motion),
        lin_err_max_mNm=window_stat("lin_err_max", np.max, motion),
        violations=violations,
        violations_measured=measured,
        solve_ms=solve_ms,
        fallback_steps=int(np.max(fallback)) if fallback is not None and fallback.size else None,
        steps=steps,
        motion_steps=(k_act if k_act is not None else steps),
        status="completed" if completed else "incomplete",
        run_status=run_status,
        bounds=bounds,
    )


def summarize(traj: Trajectory, **kwargs: Any) -> dict[str, Any]:
    """The summary.json document (:meth:`Summary.to_dict`) of :func:`summary_of` ``(traj, **kwargs)``,
    for callers that read it by key (cosim.tools.bench_system)."""
    return summary_of(traj, **kwargs).to_dict()


# --- plots -------------------------------------------------------------------------------------

def _figure(rows: int, cols: int, *, width: float, height: float) -> tuple[Any, np.ndarray]:
    from matplotlib.figure import Figure  # the object API: no pyplot state, Agg when saved

    fig = Figure(figsize=(width, height), layout="constrained")
    axes = np.asarray(fig.subplots(rows, cols, sharex=True, squeeze=False))
    return fig, axes


def _bounds_lines(ax: Any, bound: float) -> None:
    for b in (bound, -bound):
        ax.axhline(b, color="k", linestyle="--", linewidth=0.9)


def plot_tracking(traj: Trajectory, bounds: TrackingBounds, out_dir: Path, *, title: str = "",
                  controller: str = "controller", plant: str = "plant") -> list[Path]:
    """Write the report's PNGs into ``out_dir``; the paths written (plots whose data is missing
    are skipped).

    - ``motors.png`` (Fig. 5a): planned theta, theta_dot, theta_ddot per motor (measured theta and
      theta_dot thin), dashed bounds.
    - ``torques.png`` (Fig. 6): measured torque and the planned (linearized) torque per motor,
      dashed bounds.
    - ``errors.png`` (Fig. 5b): Cartesian error x, y, z over time, mm (nominal P(theta) and true tip).
    - ``path.png``: s and xi over time.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t = traj.time_s[1:]
    g = lambda name: (traj.get(name)[1:] if traj.get(name) is not None else None)  # noqa: E731
    written: list[Path] = []
    if t.size == 0:
        return written
    suffix = f" — {title}" if title else ""

    fig, axes = _figure(3, len(MOTOR_NAMES), width=16, height=8)
    rows = (("theta", "rad", bounds.theta_max_rad), ("theta_dot", "rad/s", (bounds.theta_dot_max_rad_s,) * 5),
            ("theta_ddot", "rad/s²", (bounds.theta_ddot_max_rad_s2,) * 5))
    for r, (key, unit, bnd) in enumerate(rows):
        for j, m in enumerate(MOTOR_NAMES):
            ax = axes[r, j]
            planned = g(f"{controller}.{key}_cmd_{m}")
            if planned is not None:
                ax.plot(t, planned, linewidth=1.0, label="planned")
            if key != "theta_ddot":
                measured = g(f"{plant}.{key}_{m}")
                if measured is not None:
                    ax.plot(t, measured, linewidth=0.6, alpha=0.7, label="measured")
            _bounds_lines(ax, bnd[j])
            if r == 0:
                ax.set_title(f"motor {m}")
            if j == 0:
                ax.set_ylabel(f"{key} [{unit}]")
            if r == 2:
                ax.set_xlabel("t [s]")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(f"Motor positions, velocities, accelerations{suffix}")
    written.append(out_dir / "motors.png")
    fig.savefig(written[-1], dpi=90)

    fig, axes = _figure(2, 3, width=13, height=6)
    for j, m in enumerate(TORQUE_NAMES):
        ax = axes.flat[j]
        meas, pred = g(f"{plant}.tau_{m}"), g(f"{controller}.tau_pred_{m}")
        if meas is not None:
            ax.plot(t, meas, linewidth=0.7, label="measured")
        if pred is not None:
            ax.plot(t, pred, linewidth=1.0, label="planned (linearized model)")
        _bounds_lines(ax, bounds.tau_max_mnm)
        ax.set_title(f"motor {m}")
        ax.set_ylabel("torque [mN·m]")
        if j >= 3:
            ax.set_xlabel("t [s]")
    axes.flat[0].legend(fontsize=7)
    fig.suptitle(f"Motor torques{suffix}")
    written.append(out_dir / "torques.png")
    fig.savefig(written[-1], dpi=90)

    theta = traj.stack([f"{plant}.theta_{m}" for m in MOTOR_NAMES])
    p_ref = _measurement_reference(traj.stack([f"{controller}.p_ref_{a}" for a in "xyz"]),
                                   traj.stack([f"{controller}.p_ref_meas_{a}" for a in "xyz"]))
    tip = traj.stack([f"{plant}.tip_{a}" for a in "xyz"])
    if theta is not None and p_ref is not None:
        err = (tip_position_np(theta[1:]) - p_ref[1:]) * 1e3
        fig, axes = _figure(3, 1, width=10, height=7)
        for j, a in enumerate("xyz"):
            ax = axes[j, 0]
            ax.plot(t, err[:, j], linewidth=0.9, label="nominal P(theta) - P_d")
            if tip is not None:
                ax.plot(t, (tip[1:, j] - p_ref[1:, j]) * 1e3, linewidth=0.7, alpha=0.8, label="true tip - P_d")
            ax.set_ylabel(f"error {a} [mm]")
        axes[-1, 0].set_xlabel("t [s]")
        axes[0, 0].legend(fontsize=7)
        fig.suptitle(f"Cartesian position error{suffix}")
        written.append(out_dir / "errors.png")
        fig.savefig(written[-1], dpi=90)

    s, xi = g(f"{controller}.s"), g(f"{controller}.xi")
    fig, axes = _figure(2, 1, width=10, height=5)
    if s is not None:
        axes[0, 0].plot(t, s, linewidth=0.9)
    axes[0, 0].set_ylabel("s [1]")
    if xi is not None:
        axes[1, 0].plot(t, xi, linewidth=0.9)
    axes[1, 0].axhline(1.0, color="k", linestyle="--", linewidth=0.9)
    axes[1, 0].set_ylabel("xi [1]")
    axes[1, 0].set_xlabel("t [s]")
    fig.suptitle(f"Path-speed scaling and path parameter{suffix}")
    written.append(out_dir / "path.png")
    fig.savefig(written[-1], dpi=90)
    return written


# --- the whole report --------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class TrackingReport:
    """What :func:`write_tracking_report` wrote: the summary (``summary``: the document as written,
    :meth:`Summary.to_dict`) and the files."""

    summary: Mapping[str, Any]
    summary_path: Path
    plots: tuple[Path, ...]


def write_tracking_report(out_dir: Path, *, bounds: TrackingBounds, test: int | None = None,
                          T_s: float | None = None, s_ref: float | None = None,
                          run_status: str = "completed", plots: bool = True,
                          controller: str = "controller", plant: str = "plant",
                          trajectory_csv: str = "trajectory.csv") -> TrackingReport:
    """Summarize ``out_dir/trajectory.csv`` into ``out_dir/summary.json`` and the plots.

    Raises:
        ReportError: the trajectory is missing or not a closed-loop log.
    """
    out_dir = Path(out_dir)
    traj = read_trajectory(out_dir / trajectory_csv)
    summary = summary_of(traj, bounds=bounds, test=test, T_s=T_s, s_ref=s_ref, run_status=run_status,
                         controller=controller, plant=plant)
    path = summary.write(out_dir / SUMMARY_JSON)
    title = f"test {test}" if test is not None else ""
    written = plot_tracking(traj, bounds, out_dir, title=title, controller=controller, plant=plant) if plots else []
    return TrackingReport(summary=summary.to_dict(), summary_path=path, plots=tuple(written))


def report_for_run(system: Any, out_dir: Path, run_status: str) -> TrackingReport:
    """The tracking report of a run of ``system`` (its ``[report]`` table) in ``out_dir``."""
    spec = system.report
    return write_tracking_report(out_dir, bounds=bounds_from_system(system), test=spec.test if spec else None,
                                 T_s=_parameter(system, "controller", "T"),
                                 s_ref=_parameter(system, "controller", "s_ref"), run_status=run_status)
