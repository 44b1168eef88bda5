"""The tracking report's plots (Fig. 5/6 style) of a closed-loop trajectory, one PNG per figure.

Row 0 (after initialization) is no step and enters no figure; the errors are judged against the
reference the measurement answers (:func:`cosim.paper.trajectory.measurement_reference`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np

from cosim.paper.summary import TrackingBounds
from cosim.paper.trajectory import Trajectory, measurement_reference
from plant_models.kinematics import tip_position_np
from plant_models.params import MOTOR_NAMES, TORQUE_NAMES

#: A column from step 1 on, or None if the trajectory lacks it.
_Steps = Callable[[str], "np.ndarray | None"]
_DPI = 90
#: How each kind of line is drawn in every figure: the plan dashed over the measurement, in
#: colours of their own (the measurement broad and pale), so the two stay apart where they
#: coincide; bounds black, dash-dotted.
PLANNED = {"color": "tab:blue", "linestyle": "--", "linewidth": 1.1}
MEASURED = {"color": "tab:orange", "linestyle": "-", "linewidth": 2.0, "alpha": 0.6}
BOUND = {"color": "k", "linestyle": "-.", "linewidth": 0.9}
#: tip_xy.png: the desired path P_d black and dashed, drawn over the measured tip (nominal P(theta),
#: broad and pale, as every measurement) and the plant's true tip (thin, its own colour).
DESIRED = {"color": "k", "linestyle": "--", "linewidth": 1.0}
TRUE_TIP = {"color": "tab:green", "linestyle": "-", "linewidth": 0.9}


def _figure(rows: int, cols: int, *, width: float, height: float) -> tuple[Any, np.ndarray]:
    from matplotlib.figure import Figure  # the object API: no pyplot state, Agg when saved

    fig = Figure(figsize=(width, height), layout="constrained")
    axes = np.asarray(fig.subplots(rows, cols, sharex=True, squeeze=False))
    return fig, axes


def _bounds_lines(ax: Any, bound: float) -> None:
    ax.axhline(bound, label="bound", **BOUND)
    ax.axhline(-bound, **BOUND)


def _save(fig: Any, path: Path) -> Path:
    """One legend for the whole figure, below the panels (never over the data), then the PNG."""
    entries: dict[str, Any] = {}
    for ax in fig.axes:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            entries.setdefault(label, handle)
    if entries:
        fig.legend(list(entries.values()), list(entries), loc="outside lower center", ncols=len(entries),
                   fontsize=8)
    fig.savefig(path, dpi=_DPI)
    return path


def plot_motors(t: np.ndarray, g: _Steps, bounds: TrackingBounds, path: Path, *, suffix: str,
                controller: str, plant: str) -> Path:
    """``motors.png`` (Fig. 5a): planned theta, theta_dot, theta_ddot per motor (dashed) over the
    measured theta and theta_dot, the bounds; 3 x 5 axes."""
    fig, axes = _figure(3, len(MOTOR_NAMES), width=16, height=8)
    rows = (("theta", "rad", bounds.theta_max_rad), ("theta_dot", "rad/s", (bounds.theta_dot_max_rad_s,) * 5),
            ("theta_ddot", "rad/s²", (bounds.theta_ddot_max_rad_s2,) * 5))
    for r, (key, unit, bnd) in enumerate(rows):
        for j, m in enumerate(MOTOR_NAMES):
            ax = axes[r, j]
            planned = g(f"{controller}.{key}_cmd_{m}")
            if key != "theta_ddot":
                measured = g(f"{plant}.{key}_{m}")
                if measured is not None:
                    ax.plot(t, measured, label="measured", **MEASURED)
            if planned is not None:
                ax.plot(t, planned, label="planned", **PLANNED)
            _bounds_lines(ax, bnd[j])
            if r == 0:
                ax.set_title(f"motor {m}")
            if j == 0:
                ax.set_ylabel(f"{key} [{unit}]")
            if r == 2:
                ax.set_xlabel("t [s]")
    fig.suptitle(f"Motor positions, velocities, accelerations{suffix}")
    return _save(fig, path)


def plot_torques(t: np.ndarray, g: _Steps, bounds: TrackingBounds, path: Path, *, suffix: str,
                 controller: str, plant: str) -> Path:
    """``torques.png`` (Fig. 6): measured and planned (linearized, dashed) torque per motor, the
    bounds; 2 x 3 axes."""
    fig, axes = _figure(2, 3, width=13, height=6)
    for j, m in enumerate(TORQUE_NAMES):
        ax = axes.flat[j]
        meas, pred = g(f"{plant}.tau_{m}"), g(f"{controller}.tau_pred_{m}")
        if meas is not None:
            ax.plot(t, meas, label="measured", **MEASURED)
        if pred is not None:
            ax.plot(t, pred, label="planned (linearized model)", **PLANNED)
        _bounds_lines(ax, bounds.tau_max_mnm)
        ax.set_title(f"motor {m}")
        ax.set_ylabel("torque [mN·m]")
        if j >= 3:
            ax.set_xlabel("t [s]")
    fig.suptitle(f"Motor torques{suffix}")
    return _save(fig, path)


def plot_errors(traj: Trajectory, t: np.ndarray, path: Path, *, suffix: str, controller: str,
                plant: str) -> Path | None:
    """``errors.png`` (Fig. 5b): Cartesian error x, y, z over time in mm, nominal P(theta) and
    the true tip; 3 x 1 axes. None (nothing written) without theta or p_ref."""
    theta = traj.stack([f"{plant}.theta_{m}" for m in MOTOR_NAMES])
    p_ref = measurement_reference(traj.stack([f"{controller}.p_ref_{a}" for a in "xyz"]),
                                  traj.stack([f"{controller}.p_ref_meas_{a}" for a in "xyz"]))
    tip = traj.stack([f"{plant}.tip_{a}" for a in "xyz"])
    if theta is None or p_ref is None:
        return None
    err = (tip_position_np(theta[1:]) - p_ref[1:]) * 1e3
    fig, axes = _figure(3, 1, width=10, height=7)
    for j, a in enumerate("xyz"):
        ax = axes[j, 0]
        ax.plot(t, err[:, j], color="tab:blue", linewidth=0.9, label="nominal P(theta) - P_d")
        if tip is not None:
            ax.plot(t, (tip[1:, j] - p_ref[1:, j]) * 1e3, color="tab:orange", linewidth=0.7,
                    label="true tip - P_d")
        ax.set_ylabel(f"error {a} [mm]")
    axes[-1, 0].set_xlabel("t [s]")
    fig.suptitle(f"Cartesian position error{suffix}")
    return _save(fig, path)


def plot_tip_xy(traj: Trajectory, t: np.ndarray, path: Path, *, suffix: str, controller: str,
                plant: str) -> Path | None:
    """``tip_xy.png`` (after the paper's Fig. 5): the tip path in x-y, in mm, P_d (the rows'
    ``p_ref``) against the measured tip (nominal P(theta) of the measured motor positions) and the
    true tip (the plant's ``tip_*``, when logged); below it the z error over time, in mm, of each
    against the reference the measurement answers (as in errors.png); 2 x 1 axes. None (nothing
    written) without theta or p_ref."""
    theta = traj.stack([f"{plant}.theta_{m}" for m in MOTOR_NAMES])
    p_ref = traj.stack([f"{controller}.p_ref_{a}" for a in "xyz"])
    judged = measurement_reference(p_ref, traj.stack([f"{controller}.p_ref_meas_{a}" for a in "xyz"]))
    tip = traj.stack([f"{plant}.tip_{a}" for a in "xyz"])
    if theta is None or p_ref is None:
        return None
    desired_mm, ref_mm = p_ref[1:] * 1e3, judged[1:] * 1e3
    measured_mm = tip_position_np(theta[1:]) * 1e3
    true_mm = tip[1:] * 1e3 if tip is not None else None
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 10), layout="constrained")
    xy, z = fig.subplots(2, 1, height_ratios=(3, 1))
    xy.plot(measured_mm[:, 0], measured_mm[:, 1], label="measured tip P(theta)", **MEASURED)
    z.plot(t, measured_mm[:, 2] - ref_mm[:, 2], label="measured tip P(theta)", **MEASURED)
    if true_mm is not None:
        xy.plot(true_mm[:, 0], true_mm[:, 1], label="true tip (plant)", **TRUE_TIP)
        z.plot(t, true_mm[:, 2] - ref_mm[:, 2], label="true tip (plant)", **TRUE_TIP)
    xy.plot(desired_mm[:, 0], desired_mm[:, 1], label="P_d", **DESIRED)
    xy.plot(desired_mm[:1, 0], desired_mm[:1, 1], linestyle="none", marker="o", color="k", markersize=5,
            label="start")
    z.axhline(0.0, **DESIRED)
    xy.set_aspect("equal", adjustable="datalim")  # a circle stays a circle
    xy.set_xlabel("x [mm]")
    xy.set_ylabel("y [mm]")
    xy.set_title("tip path, x-y")
    z.set_xlabel("t [s]")
    z.set_ylabel("z - z of P_d [mm]")
    z.set_title("z error")
    fig.suptitle(f"Tip path{suffix}")
    return _save(fig, path)


def plot_path(t: np.ndarray, g: _Steps, path: Path, *, suffix: str, controller: str,
              s_ref: float | None = None) -> Path:
    """``path.png``: s against s_ref (when known) and xi against its end, 1, over time; 2 x 1 axes."""
    s, xi = g(f"{controller}.s"), g(f"{controller}.xi")
    fig, axes = _figure(2, 1, width=10, height=5)
    if s is not None:
        axes[0, 0].plot(t, s, color="tab:blue", linewidth=0.9, label="s")
    if s_ref is not None:
        axes[0, 0].axhline(s_ref, color="k", linestyle="--", linewidth=0.9, label=f"s_ref = {s_ref:g}")
    axes[0, 0].set_ylabel("s [1]")
    if xi is not None:
        axes[1, 0].plot(t, xi, color="tab:green", linewidth=0.9, label="xi")
    axes[1, 0].axhline(1.0, color="k", linestyle=":", linewidth=0.9, label="end of the path, xi = 1")
    axes[1, 0].set_ylabel("xi [1]")
    axes[1, 0].set_xlabel("t [s]")
    fig.suptitle(f"Path-speed scaling and path parameter{suffix}")
    return _save(fig, path)


def plot_tracking(traj: Trajectory, bounds: TrackingBounds, out_dir: Path, *, title: str = "",
                  s_ref: float | None = None, controller: str = "controller", plant: str = "plant") -> list[Path]:
    """Write the report's PNGs into ``out_dir``: ``motors.png``, ``torques.png``, ``errors.png``,
    ``tip_xy.png`` and ``path.png`` (see each ``plot_*``), each titled with ``title``; the paths written (plots
    whose data is missing are skipped; nothing for a trajectory without steps)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t = traj.time_s[1:]
    g = lambda name: (traj.get(name)[1:] if traj.get(name) is not None else None)  # noqa: E731
    if t.size == 0:
        return []
    names = {"suffix": f" — {title}" if title else "", "controller": controller}
    written = [plot_motors(t, g, bounds, out_dir / "motors.png", plant=plant, **names),
               plot_torques(t, g, bounds, out_dir / "torques.png", plant=plant, **names),
               plot_errors(traj, t, out_dir / "errors.png", plant=plant, **names),
               plot_tip_xy(traj, t, out_dir / "tip_xy.png", plant=plant, **names),
               plot_path(t, g, out_dir / "path.png", s_ref=s_ref, **names)]
    return [p for p in written if p is not None]
