"""The tracking report of a closed-loop run: ``summary.json`` and Fig. 5/6-style plots.

Read from the run's ``trajectory.csv`` (columns ``controller.*`` and ``plant.*``; see
:mod:`cosim.core.run_log`), after the run, so a failed or interrupted run still gets a report of
what it logged (marked ``incomplete``). The log is read by :mod:`cosim.paper.trajectory`, the plots
drawn by :mod:`cosim.paper.tracking_plots` (both re-exported here).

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

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from cosim.paper.scenarios import system_path
from cosim.paper.summary import START_TRANSIENT_S, SUMMARY_JSON, MeasuredViolations, SolveTimes, Summary, TrackingBounds, Violations
from cosim.paper.tracking_plots import plot_tracking
from cosim.paper.trajectory import ReportError, Trajectory, measurement_reference, read_trajectory
from plant_models.kinematics import tip_position_np
from plant_models.params import MOTOR_NAMES, STEP_S, THETA_MAX_RAD, TORQUE_NAMES

__all__ = ["BOUND_PARAMETERS", "VIOLATION_RTOL", "ReportError", "TrackingReport", "Trajectory", "bounds_from_system",
           "plot_tracking", "read_trajectory", "report_for_run", "run_name", "summarize", "summary_of",
           "write_tracking_report"]

#: Relative tolerance above a bound before a value counts as a violation.
VIOLATION_RTOL = 1e-9
#: Controller FMU parameters the bounds come from (names fixed by the controller FMU).
BOUND_PARAMETERS = ("tau_max", "theta_dot_max", "theta_ddot_max") + tuple(f"theta_max_{m}" for m in MOTOR_NAMES)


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


def _motion_window(xi: np.ndarray) -> tuple[int | None, slice]:
    """k_act, the first step where xi reaches 1 (None if never), and the motion's rows 1 .. k_act."""
    reached = np.nonzero(xi[1:] >= 1.0)[0]
    k_act = int(reached[0]) + 1 if reached.size else None
    return k_act, slice(1, (k_act + 1) if k_act is not None else xi.shape[0])


def _tracking_errors(traj: Trajectory, motion: slice, c: Callable[[str], str], p: Callable[[str], str]
                     ) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """(err, err_row, err_true), each (motion rows, 3) m or None: nominal P(theta) against the
    reference the measurement answers and against the row's p_ref, and the true tip against the former."""
    theta = traj.stack([p(f"theta_{m}") for m in MOTOR_NAMES])
    p_ref = traj.stack([c(f"p_ref_{a}") for a in "xyz"])
    tip = traj.stack([p(f"tip_{a}") for a in "xyz"])
    p_meas = traj.stack([c(f"p_ref_meas_{a}") for a in "xyz"])
    judged = measurement_reference(p_ref, p_meas)
    err_row = (tip_position_np(theta[motion]) - p_ref[motion]) if theta is not None and p_ref is not None else None
    err = (tip_position_np(theta[motion]) - judged[motion]) if theta is not None and judged is not None else None
    err_true = (tip[motion] - judged[motion]) if tip is not None and judged is not None else None
    return err, err_row, err_true


def _abs_max(values: np.ndarray | None) -> float | None:
    return float(np.max(np.abs(values))) if values is not None and values.size else None


def _settled_model_torque(traj: Trajectory, c: Callable[[str], str]) -> float | None:
    """The largest planned |torque| (mN·m) from t = START_TRANSIENT_S on (None without those rows):
    what the controller held once it had left the start state, which no weights can change."""
    tau = traj.stack([c(f"tau_pred_{m}") for m in TORQUE_NAMES])
    if tau is None:
        return None
    return _abs_max(tau[traj.time_s >= START_TRANSIENT_S - 1e-9])


def _measured_acceleration(theta_dot: np.ndarray | None, sample_time: np.ndarray | None,
                           step_s: float) -> np.ndarray | None:
    """The measured theta_ddot (m, 5) rad/s² by finite differences of the measured velocity: over
    one step (row k+1 - row k) for a plant in lock-step; over the time between the robot's own
    samples where the plant slot gives it (``sample_time``, the HIL adapter: its states arrive one
    step, two or none apart with the clocks' phase, so a difference per master step doubled or
    hid the robot's acceleration). A row whose sample is not newer (held, or a new session's)
    gives no difference."""
    if theta_dot is None:
        return None
    if sample_time is None:
        return np.diff(theta_dot, axis=0) / step_s
    # the rows that carry a sample newer than the row before (a held state repeats its time)
    rows = np.flatnonzero(np.concatenate(([True], np.diff(sample_time) > 1e-6)))
    dv, dt = np.diff(theta_dot[rows], axis=0), np.diff(sample_time[rows])
    apart = dt > 1e-6  # across a new session the time starts again: no difference there
    return dv[apart] / dt[apart, None]


def _bound_checks(traj: Trajectory, bounds: TrackingBounds, every: slice, c: Callable[[str], str],
                  p: Callable[[str], str], step_s: float
                  ) -> tuple[Violations, MeasuredViolations, float | None, float | None]:
    """The commanded and measured bound violations over ``every`` step, and the largest measured
    and planned |torque| (mN·m, None without data)."""
    theta = traj.stack([p(f"theta_{m}") for m in MOTOR_NAMES])
    theta_dot = traj.stack([p(f"theta_dot_{m}") for m in MOTOR_NAMES])
    tau = traj.stack([p(f"tau_{m}") for m in TORQUE_NAMES])
    cmd = {key: traj.stack([c(f"{key}_cmd_{m}") for m in MOTOR_NAMES]) for key in ("theta", "theta_dot", "theta_ddot")}
    theta_max = np.asarray(bounds.theta_max_rad)
    sel = lambda a: a[every] if a is not None else None  # noqa: E731
    tau_steps = sel(tau)
    tau_abs = _abs_max(tau_steps)
    # The torque the controller planned with (the linearized networks): what the MPC itself held,
    # beside the measured torque, which adds model error and sensor noise.
    tau_model_abs = _abs_max(sel(traj.stack([c(f"tau_pred_{m}") for m in TORQUE_NAMES])))
    violations = Violations(
        theta=_count_beyond(sel(cmd["theta"]), theta_max),
        theta_dot=_count_beyond(sel(cmd["theta_dot"]), bounds.theta_dot_max_rad_s),
        theta_ddot=_count_beyond(sel(cmd["theta_ddot"]), bounds.theta_ddot_max_rad_s2),
        tau=_count_beyond(tau_steps, bounds.tau_max_mnm),
        tau_excess_max_mNm=(_num(max(tau_abs - bounds.tau_max_mnm, 0.0)) if tau_abs is not None else None),
    )
    acc_measured = _measured_acceleration(theta_dot, traj.columns.get(p("sample_time")), step_s)
    measured = MeasuredViolations(
        theta=_count_beyond(sel(theta), theta_max),
        theta_dot=_count_beyond(sel(theta_dot), bounds.theta_dot_max_rad_s),
        theta_ddot=_count_beyond(acc_measured, bounds.theta_ddot_max_rad_s2),
    )
    return violations, measured, tau_abs, tau_model_abs


def _window_stat(col: np.ndarray | None, fn: Any, where: slice) -> float | None:
    """``fn`` of a column over ``where``; None without the column or rows."""
    if col is None or col[where].size == 0:
        return None
    return _num(fn(col[where]))


def _solve_times(solve: np.ndarray | None, every: slice) -> SolveTimes | None:
    if solve is None or not solve[every].size:
        return None
    s = solve[every]
    return SolveTimes(median=_num(np.median(s)), p99=_num(np.percentile(s, 99)), max=_num(np.max(s)))


def summary_of(traj: Trajectory, *, bounds: TrackingBounds, test: int | None = None, title: str | None = None,
               T_s: float | None = None, s_ref: float | None = None, run_status: str = "completed",
               controller: str = "controller", plant: str = "plant", step_s: float = STEP_S) -> Summary:
    """The :class:`cosim.paper.summary.Summary` of a closed-loop trajectory (see the module docstring).

    test, title, T_s, s_ref: the set-up, as given. err_max_mm is judged against the reference the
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
    k_act, motion = _motion_window(xi)
    every = slice(1, n)
    err, err_row, err_true = _tracking_errors(traj, motion, c, p)
    violations, measured, tau_abs, tau_model_abs = _bound_checks(traj, bounds, every, c, p, step_s)
    fallback = traj.get(c("fallback_count"))
    completed = run_status == "completed" and k_act is not None
    return Summary(
        test=test,
        title=title,
        T_s=_num(T_s),
        s_ref=_num(s_ref),
        T_act_s=_num(traj.time_s[k_act]) if k_act is not None else None,
        xi_end=_num(xi[-1]) if steps else None,
        err_max_mm=_axis_max_mm(err),
        err_row_max_mm=_axis_max_mm(err_row),
        err_true_max_mm=_axis_max_mm(err_true),
        tau_abs_max_mNm=_num(tau_abs),
        tau_model_abs_max_mNm=_num(tau_model_abs),
        tau_model_settled_max_mNm=_num(_settled_model_torque(traj, c)),
        s_mean=_window_stat(traj.get(c("s")), np.mean, motion),
        lin_err_max_mNm=_window_stat(traj.get(c("lin_err_max")), np.max, motion),
        violations=violations,
        violations_measured=measured,
        solve_ms=_solve_times(traj.get(c("solve_time")), every),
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


# --- the whole report --------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class TrackingReport:
    """What :func:`write_tracking_report` wrote: the summary (``summary``: the document as written,
    :meth:`Summary.to_dict`), the files, and ``line``: the summary in words with its file."""

    summary: Mapping[str, Any]
    summary_path: Path
    plots: tuple[Path, ...]
    line: str


def write_tracking_report(out_dir: Path, *, bounds: TrackingBounds, test: int | None = None,
                          title: str | None = None, T_s: float | None = None, s_ref: float | None = None,
                          run_status: str = "completed", plots: bool = True,
                          controller: str = "controller", plant: str = "plant",
                          trajectory_csv: str = "trajectory.csv") -> TrackingReport:
    """Summarize ``out_dir/trajectory.csv`` into ``out_dir/summary.json`` and the plots.

    ``title`` names the run in both (default ``test N`` for a ``test``, else none); ``s_ref`` is
    drawn in path.png.

    Raises:
        ReportError: the trajectory is missing or not a closed-loop log.
    """
    out_dir = Path(out_dir)
    traj = read_trajectory(out_dir / trajectory_csv)
    title = title if title is not None else (f"test {test}" if test is not None else None)
    summary = summary_of(traj, bounds=bounds, test=test, title=title, T_s=T_s, s_ref=s_ref, run_status=run_status,
                         controller=controller, plant=plant)
    path = summary.write(out_dir / SUMMARY_JSON)
    written = (plot_tracking(traj, bounds, out_dir, title=title or "", s_ref=summary.s_ref, controller=controller,
                             plant=plant) if plots else [])
    return TrackingReport(summary=summary.to_dict(), summary_path=path, plots=tuple(written),
                          line=f"{summary.line()} -> {path}")


def run_name(system: Any) -> tuple[int | None, str | None]:
    """(test, title) of a run of ``system``: the paper's test only for the paper's own file
    (``systems/testN.toml`` with ``[report] test = N``), so a copy elsewhere, edited or not, is
    not passed off as the paper's run; the title is ``[report] title``, else ``test N`` for the
    paper's run, else the system file's stem."""
    spec = system.report
    path = Path(system.path).resolve() if system.path is not None else None
    test = spec.test if spec is not None else None
    if test is not None and path != system_path(test).resolve():
        test = None
    if spec is not None and spec.title is not None:
        return test, spec.title
    if test is not None:
        return test, f"test {test}"
    return None, path.stem if path is not None else None


def report_for_run(system: Any, out_dir: Path, run_status: str) -> TrackingReport:
    """The tracking report of a run of ``system`` (its ``[report]`` table) in ``out_dir``; named
    by :func:`run_name`."""
    test, title = run_name(system)
    return write_tracking_report(out_dir, bounds=bounds_from_system(system), test=test, title=title,
                                 T_s=_parameter(system, "controller", "T"),
                                 s_ref=_parameter(system, "controller", "s_ref"), run_status=run_status)
