"""Configuration of the MPC: the paper's problem (2a)-(2h), its bounds and weights, the solver choice.

Defaults are the paper's (section IV-B, paper-settings.md): N = 10, dt = 10 ms, the weights
Wp = 1e8 (P in m), Ws = 10, Wt = 1e2 (torques in mN·m), Wa = 1e-2, Wsigma = 1e6, the motor
position bounds ±[280, 55, 47, 74, 74] rad and the path of eq. (4). Velocity, acceleration and
torque bounds default to Table II test 1 (±10 rad/s, ±10 rad/s², ±1 mN·m).

These defaults are the controller FMU's too: every start value of its parameter table
(:mod:`fmu_controller.controller_spec`) is read from the fields here, never written again.

Per-motor fields accept a scalar (same value for every motor) or a sequence of 5 (6 for the
torques); they are stored as tuples of floats. A lower bound left at None mirrors the upper one.
Every check raises :class:`~fmu_controller.errors.MpcConfigError` naming the field, the value and
what was expected; the field (and the motor's index) are also its ``field`` and ``index``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Sequence

from fmu_controller.config_checks import (AT_LEAST_ONE, POSITIVE, WEIGHT, check_fields, checked, choice, integer,
                                          real)
from fmu_controller.errors import MpcConfigError
from plant_models import params as P
from plant_models.paths.base import TipPath
from plant_models.paths.errors import PathError
from plant_models.paths.spec import PathSpec, build_path

#: QP solvers of the real-time iteration. "daqp" (the default) calls the DAQP package directly on
#: the dense QP without slack variables (:mod:`fmu_controller.qp_daqp`, measured ~10x faster per
#: step than the casadi plugins here); the others are casadi conic plugins that load and solve the
#: condensed QP on this machine. hpipm is left out (it needs the OCP structure and ignores warm
#: starts); fatrop likewise wants OCP structure.
QP_BACKENDS: tuple[str, ...] = ("qpoases", "osqp", "daqp", "qrqp", "proxqp")
#: Where a step's initial velocity comes from: the measurement, or the previous plan's theta_dot_1
#: (the commanded velocity; the position always comes from the measurement).
VELOCITY_ANCHORS: tuple[str, ...] = ("measured", "plan")
#: Longest measurement delay the plan compensates (50 ms); a longer one is a link fault, which the
#: HIL adapter's watchdog handles, not something to predict across.
MAX_MEASUREMENT_DELAY_STEPS = 5
#: measurement_delay_steps value meaning "from the echo" (the default).
ECHO_DELAY = -1
#: How a step is solved: one Gauss-Newton QP (real-time iteration) or the full NLP with ipopt.
SOLVER_MODES: tuple[str, ...] = ("rti", "nlp")

Floats = tuple[float, ...]
#: The path fields' defaults: the PathSpec's (the paper's circle).
_PATH = PathSpec()


def _vector(name: str, value: Any, n: int) -> Floats:
    """``value`` as a tuple of ``n`` finite floats (a scalar is repeated)."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        items = [float(value)] * n
    else:
        try:
            items = [float(v) for v in value]
        except (TypeError, ValueError) as exc:
            raise MpcConfigError(f"{name}: expected a number or a sequence of {n} numbers, got {value!r}",
                                 field=name) from exc
        if len(items) != n:
            raise MpcConfigError(f"{name}: expected {n} values, got {len(items)} ({value!r})", field=name)
    bad = [i for i, v in enumerate(items) if not math.isfinite(v)]
    if bad:  # a sequence's first non-finite entry is named; a scalar is the whole field
        raise MpcConfigError(f"{name}: expected finite values, got {value!r}", field=name,
                             index=None if isinstance(value, (int, float)) else bad[0])
    return tuple(items)


@dataclass(frozen=True, kw_only=True)
class MpcConfig:
    """Everything the MPC needs besides the torque model. SI units; torques in mN·m.

    Bounds (per motor, 5 values; torques 6 values in TORQUE_NAMES order):
        theta_max_rad / theta_min_rad: motor position bounds (2c).
        theta_dot_max_rad_s / theta_dot_min_rad_s: velocity bounds (2d); min <= 0 <= max.
        theta_ddot_max_rad_s2 / theta_ddot_min_rad_s2: acceleration bounds (2e); min < 0 < max,
            so every motor can brake.
        tau_max_mnm / tau_min_mnm: motor torque bounds (2f), softened by the slacks sigma.
    Weights (diagonals, >= 0): w_p (3, on P in m), w_s, w_t (6, on mN·m), w_a (5), w_sigma (6).
    Path: path_shape and the fields of :class:`~plant_models.paths.spec.PathSpec` of the same
        names (the circle of eq. 4 by default: path_radius_m, path_z_m, path_alpha_f_rad; an
        ellipse; a polyline or a spline through the waypoints of path_file), built once into
        :attr:`path`; path_period_s (T): the time of the whole path at s = 1; s_ref.
    Horizon: horizon (N >= 1), dt_s (must equal STEP_S = 0.01 s: the FMU step).
    posture_weight: weight of the null-space posture term (0 disables it), on the motor positions
        scaled by their half range, pulling toward the inverse-kinematics posture along the path.
        That posture is where the torque model's training data were taken (the paper's protocol
        excites the IK postures of the circle); 1e4 keeps the closed loop there. Measured on
        Table II test 1: at 1e2 the plan wanders into postures the networks never saw and the
        measured wrist torque departs from the model by 0.47 mN·m RMS (peak 0.94); at 1e4 by
        0.08 (peak 0.55, under the bound).
    viability_factor: the braking constraint uses c = viability_factor * v_max / |a_brake|;
        >= 1 keeps the constrained set control-invariant (see safety.py).
    backend: one of QP_BACKENDS ("daqp": direct DAQP, qpOASES answering what it cannot);
        solver_mode: one of SOLVER_MODES.
    rti_iterations: Gauss-Newton QPs per step (1 = real-time iteration).
    qp_max_iter, nlp_max_iter: iteration limits of the QP backend and ipopt.
    feasibility_tol: how far a solver's answer may break a constraint before it counts as failed,
        and the change above which the shield reports a repair (rad, rad/s, rad/s², mN·m).
    velocity_anchor: one of VELOCITY_ANCHORS. "plan" (the default, always the velocity of the plan
        at the handover point, whatever the measurement says) suits a position-servoed plant whose
        measured velocity lags the command (the servo closes the loop on the commanded motion).
    fallback_tol_rad: largest distance of the measured position from the previous plan's
        prediction for which the shifted previous plan is still used as a fallback (only that: the
        velocity anchor never switches on it).
    solve_time_budget_s: wall-time budget of a step's solve (linearization, QP data and QP), s;
        an answer that took longer is not used and the step takes the fallback path, as for a
        failed solve (a late command is as useless to a real-time loop as a wrong one). None: no
        budget.
    weights: a weight preset (:mod:`fmu_controller.weight_presets`): "paper" (the defaults, the
        paper's weights) or a preset of ``data/weight_presets.toml``, which sets the weights left at
        their defaults.
    measurement_delay_steps: ECHO_DELAY (-1, the default): the delay is read every step from the
        plant slot's echo of the plan point it had applied (``applied_step``, ``applied_point``),
        see :mod:`fmu_controller.mpc`; without an echo the loop is taken as lock-step (delay 0).
        0..MAX_MEASUREMENT_DELAY_STEPS: a fixed delay, for a plant slot that echoes nothing (whole
        steps between the measured state and the moment this step's command starts to act; the plan
        starts from the measurement advanced by the increments of the commands on their way). A
        fixed delay is right only if the loop's timing never varies, which a robot on its own clock
        does not promise (the HIL divergence of 2026-12-18).
    """

    horizon: int = checked(10, AT_LEAST_ONE)
    dt_s: float = P.STEP_S
    theta_max_rad: Sequence[float] = P.THETA_MAX_RAD
    theta_min_rad: Sequence[float] | None = None
    theta_dot_max_rad_s: Sequence[float] | float = 10.0
    theta_dot_min_rad_s: Sequence[float] | float | None = None
    theta_ddot_max_rad_s2: Sequence[float] | float = 10.0
    theta_ddot_min_rad_s2: Sequence[float] | float | None = None
    tau_max_mnm: Sequence[float] | float = 1.0
    tau_min_mnm: Sequence[float] | float | None = None
    w_p: Sequence[float] | float = 1e8
    w_s: float = checked(10.0, WEIGHT)
    w_t: Sequence[float] | float = 1e2
    w_a: Sequence[float] | float = 1e-2
    w_sigma: Sequence[float] | float = 1e6
    path_shape: str = _PATH.path_shape
    path_radius_m: float = _PATH.path_radius_m
    path_z_m: float = _PATH.path_z_m
    path_alpha_f_rad: float = _PATH.path_alpha_f_rad
    path_ellipse_centre_m: Sequence[float] = _PATH.path_ellipse_centre_m
    path_ellipse_axes_m: Sequence[float] = _PATH.path_ellipse_axes_m
    path_ellipse_heading_rad: float = _PATH.path_ellipse_heading_rad
    path_ellipse_tilt_rad: float = _PATH.path_ellipse_tilt_rad
    path_file: str = _PATH.path_file
    path_corner_radius_m: float = _PATH.path_corner_radius_m
    path_period_s: float = checked(30.0, POSITIVE)
    s_ref: float = checked(1.0, real(low=0, high=1, note="eq. 2g"))
    posture_weight: float = checked(1e4, WEIGHT)
    viability_factor: float = checked(1.0, real(low=1, note="below 1 the braking set is not control-invariant"))
    backend: str = checked("daqp", choice(QP_BACKENDS))
    solver_mode: str = checked("rti", choice(SOLVER_MODES))
    rti_iterations: int = checked(1, AT_LEAST_ONE)
    velocity_anchor: str = checked("plan", choice(VELOCITY_ANCHORS))
    qp_max_iter: int = checked(1000, AT_LEAST_ONE)
    nlp_max_iter: int = checked(200, AT_LEAST_ONE)
    feasibility_tol: float = checked(1e-6, POSITIVE)
    fallback_tol_rad: float = checked(0.05, POSITIVE)
    solve_time_budget_s: float | None = checked(None, real(low=0, low_open=True, optional=True, note="seconds"))
    measurement_delay_steps: int = checked(ECHO_DELAY, integer(
        low=ECHO_DELAY, high=MAX_MEASUREMENT_DELAY_STEPS,
        text=f"{ECHO_DELAY} (from the echo) or an integer from 0 to {MAX_MEASUREMENT_DELAY_STEPS}"))
    weights: str = "paper"

    def __post_init__(self) -> None:
        """Check every field (module docstring); per-motor fields are stored as tuples of floats.

        First the weight preset, then each field's own check (:func:`~fmu_controller.config_checks.
        check_fields`, in field order), then what relates fields: the step, the bound pairs, the
        weight vectors, the path."""
        self._apply_preset()
        check_fields(self)
        self._check_step()
        self._check_bounds()
        self._check_weights()
        self._check_path()
        object.__setattr__(self, "dt_s", float(self.dt_s))

    def _apply_preset(self) -> None:
        """The weight preset ``weights`` sets the weights still at their defaults (weight_presets)."""
        from fmu_controller.weight_presets import preset

        defaults = {f.name: f.default for f in dataclasses.fields(self)}
        for name, value in preset(self.weights).items():
            if getattr(self, name) == defaults[name]:
                object.__setattr__(self, name, value)

    def _check_step(self) -> None:
        if not (isinstance(self.dt_s, (int, float)) and abs(float(self.dt_s) - P.STEP_S) < 1e-12):
            raise MpcConfigError(f"dt_s: expected {P.STEP_S} (the FMU communication step), got {self.dt_s!r}",
                                 field="dt_s")

    def _check_bounds(self) -> None:
        """The bound pairs (2c)-(2f): lower below upper, a missing lower one mirrored; standing still
        allowed and every motor able to brake."""
        n, nt = P.N_MOTORS, P.N_TORQUES
        pairs = (("theta", "_rad", n), ("theta_dot", "_rad_s", n), ("theta_ddot", "_rad_s2", n), ("tau", "_mnm", nt))
        for stem, unit, size in pairs:
            hi_name, lo_name = f"{stem}_max{unit}", f"{stem}_min{unit}"
            hi = _vector(hi_name, getattr(self, hi_name), size)
            lo_raw = getattr(self, lo_name)
            lo = tuple(-v for v in hi) if lo_raw is None else _vector(lo_name, lo_raw, size)
            at_fault = hi_name if lo_raw is None else lo_name  # a mirrored lower bound is the upper one's
            for i, (a, b) in enumerate(zip(lo, hi)):
                if not a < b:
                    raise MpcConfigError(f"{lo_name}[{i}]: expected below {hi_name}[{i}] = {b}, got {a}",
                                         field=at_fault, index=i)
            object.__setattr__(self, hi_name, hi)
            object.__setattr__(self, lo_name, lo)
        for i, (a, b) in enumerate(zip(self.theta_dot_min_rad_s, self.theta_dot_max_rad_s)):
            if not a <= 0.0 <= b:
                raise MpcConfigError(
                    f"theta_dot bounds[{i}]: expected min <= 0 <= max (standing still allowed), got [{a}, {b}]",
                    field="theta_dot_max_rad_s" if b < 0.0 else "theta_dot_min_rad_s", index=i)
        for i, (a, b) in enumerate(zip(self.theta_ddot_min_rad_s2, self.theta_ddot_max_rad_s2)):
            if not a < 0.0 < b:
                raise MpcConfigError(
                    f"theta_ddot bounds[{i}]: expected min < 0 < max (every motor must brake), got [{a}, {b}]",
                    field="theta_ddot_max_rad_s2" if b <= 0.0 else "theta_ddot_min_rad_s2", index=i)

    def _check_weights(self) -> None:
        n, nt = P.N_MOTORS, P.N_TORQUES
        for name, size in (("w_p", 3), ("w_t", nt), ("w_a", n), ("w_sigma", nt)):
            vec = _vector(name, getattr(self, name), size)
            if any(v < 0.0 for v in vec):
                raise MpcConfigError(f"{name}: expected weights >= 0, got {list(vec)}", field=name)
            object.__setattr__(self, name, vec)
        if min(self.w_sigma) <= 0.0:
            raise MpcConfigError(f"w_sigma: expected weights > 0 (the slacks must cost), got {list(self.w_sigma)}",
                                 field="w_sigma")

    def _check_path(self) -> None:
        """The path: its PathSpec's checks, then its build (a waypoint file is read here)."""
        try:
            spec = self.path_spec()
            path = build_path(spec)
        except PathError as exc:
            text = str(exc) if str(exc).startswith(f"{exc.field}") else f"{exc.field}: {exc}"
            raise MpcConfigError(text, field=exc.field, index=exc.index) from exc
        for name in spec.__dataclass_fields__:
            object.__setattr__(self, name, getattr(spec, name))
        object.__setattr__(self, "_path", path)

    def path_spec(self) -> PathSpec:
        """The path fields as a :class:`~plant_models.paths.spec.PathSpec` (PathError if one is invalid)."""
        return PathSpec(**{name: getattr(self, name) for name in PathSpec.__dataclass_fields__})

    @property
    def path(self) -> TipPath:
        """The configured path P_d(xi), built once when the configuration was checked."""
        return self._path  # type: ignore[attr-defined]  # set in __post_init__

    # --- derived quantities -----------------------------------------------------------------------

    def braking_gains_s(self) -> tuple[Floats, Floats]:
        """Viability gains (c_up, c_low) in s per motor; see :mod:`fmu_controller.safety`.

        c_up = f·v_max/|a_min| (braking a positive velocity uses the negative acceleration bound),
        c_low = f·|v_min|/a_max; both at least dt/2, which the discrete-time invariance needs.
        """
        f, half_dt = float(self.viability_factor), 0.5 * self.dt_s
        c_up = tuple(max(f * v / -a, half_dt) for v, a in zip(self.theta_dot_max_rad_s, self.theta_ddot_min_rad_s2))
        c_low = tuple(max(f * -v / a, half_dt) for v, a in zip(self.theta_dot_min_rad_s, self.theta_ddot_max_rad_s2))
        return c_up, c_low
