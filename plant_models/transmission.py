"""The simulated Micro-IGES: six servoed motors driving the joints through tendon pairs (pure numpy).

This is the robot as hardware behaves, not the nominal model the controller uses. Per motor
(:data:`~plant_models.params.TORQUE_NAMES`; jaw 2 is commanded equal to jaw 1):

- **Position servo**: PID on motor position with velocity feed-forward,
  ``tau = Kp·(r − theta) + Kd·(theta_dot_cmd − theta_dot) + Ki·∫(r − theta)``, saturated at
  ±``tau_max_nm`` (the integral freezes while saturated). The reference ``r`` ramps linearly from
  the previous position command to the new one over each 10 ms step (interpolated position mode),
  so a ``theta_cmd`` is the desired position at the *end* of the step.
- **Motor**: inertia, viscous friction and a Dahl friction state ``z`` (rate-independent,
  direction-dependent hysteresis, ``dz/dtheta = (1 − z·sign(dtheta)) / presliding``). Its level
  is the Coulomb level plus ``tension_friction_coeff`` × the tendon load (capstan friction grows
  with tension).
- **Tendon pair per bending joint** (:data:`~plant_models.plant_params.TENDON_NAMES`): a linear
  spring with a backlash dead zone between the capstan travel ``c`` and the joint-side travel
  ``x`` (both in rad of capstan), ``F = k·dz(c − x, backlash/2)``. Each elbow motor drives two
  capstans, the second geared 1:2 (``c_b = theta/2``, its load reflected ×1/2).
- **Flexible section**: massless joint side, ``damping·dx/dt = F − E(x)``. The elastic return
  ``E(x) = k_q·q(x)·q'(x)`` comes from a joint stiffness ``k_q`` at the joint angle
  ``q(x) = 2·asin(kappa·x)``, the nominal map applied to the joint-side travel. With rigid,
  backlash-free tendons the true joints are exactly the nominal ``kinematics.joint_angles``.
- **Roll**: rigid shaft through the 20:1 reduction; bearing friction is part of the roll motor's
  viscous and Coulomb terms, and the shaft's inertia is part of its inertia.
- **Measured torque** = the servo's applied torque averaged over the step (the drive's filtered
  current) plus seeded Gaussian noise, in mN·m.

Integration: fixed ``substeps`` per 10 ms step, deterministic. Each substep is semi-implicit.
The linear servo loop (P and D terms, motor inertia, viscous friction) takes backward Euler:
the servo acts on the end-of-substep position and velocity, so it is unconditionally stable
and adds no sampling lag. The saturated torque is found by solving unsaturated and clipping.
Position follows from the new velocity. The Dahl state takes implicit Euler,
``z⁺ = (z + d)/(1 + |d|)`` with ``d = dtheta/presliding``, which keeps ``|z| ≤ 1`` for any
displacement. The joint side takes implicit Euler with the dead zone solved exactly: the three
candidate solutions (slack, pulled, pushed) are ordered, and the true one is their median. The
elastic return is linearised about the joint state at the start of each 10 ms step (it changes
by <1 % of its value over a step at the circle's speeds), and the friction level is evaluated
at the tendon load of the start of the step. Only the tendon load on the motor and the Dahl
friction force are explicit in a substep; their stiffness is ~1/10 of the servo's, so they are
stable at the 5 ms default. Every array op is vectorised over the motors (6) or the tendon pairs (7).

Commands: a command with any non-finite entry is rejected. The motors hold the last valid
position with zero velocity feed-forward; the rejection is counted and a warning is given once
per burst. A position outside the motor bounds, or a velocity feed-forward beyond
``theta_dot_cmd_max_rad_s``, is clamped and counted the same way, like a servo's software limits.
A step marked not valid (the contract's ``cmd_valid`` false) holds the last valid position the
same way, without counting: nobody sent a command (at start the motors hold ``theta0``).
"""

from __future__ import annotations

import logging
from typing import Callable, Sequence

import numpy as np

from plant_models import params as P
from plant_models.plant_outputs import N_OUTPUTS, OUTPUT_LAYOUT, PlantOutputs  # noqa: F401 - public here
from plant_models.plant_params import N_TENDONS, PlantConfigError, PlantParams
from plant_models.tip_position import tip_from_joints

_LOG = logging.getLogger(__name__)

#: Motor (index into TORQUE_NAMES) that drives each tendon pair, and the capstan's gear ratio.
TENDON_MOTOR: tuple[int, ...] = (1, 1, 2, 2, 3, 4, 5)
TENDON_GEAR: tuple[float, ...] = (1.0, P.ELBOW_COUPLING, 1.0, P.ELBOW_COUPLING, 1.0, 1.0, 1.0)
#: kappa of q = 2·asin(kappa·c) for each tendon pair's capstan travel c (nominal map per joint).
TENDON_KAPPA: tuple[float, ...] = (P.KAPPA_E1, P.KAPPA_E1, P.KAPPA_E2, P.KAPPA_E2, P.KAPPA_W, P.KAPPA_J, P.KAPPA_J)

# asin's argument is held inside this: the motor bounds keep kappa·x ≤ sin(35°) ≈ 0.57, so it only
# guards a state pushed far beyond the bounds from producing NaN.
_U_MAX = 0.999
_MOTOR_BOUNDS_RAD = np.asarray(P.THETA_MAX_RAD, dtype=float)
_NOISE_BLOCK = 1024  # steps of torque noise drawn per generator call
# The (10,) command [theta_cmd, theta_dot_cmd] → the six motors' positions, then velocities.
_COMMAND_TO_MOTORS = np.array([0, 1, 2, 3, 4, 4, 5, 6, 7, 8, 9, 9])


class TendonPlant:
    """The tendon-driven robot, advanced in fixed 10 ms steps.

    ``theta0`` (5,) rad: initial motor positions of R, e1, e2, W, j1 (default zeros), within the
    motor bounds. The plant starts at rest there with the tendons already carrying the elastic
    load (no start transient). ``warn`` receives the command-fault warnings (default: this
    module's logger). ``step_s``: the step, 0 < s <= 10 ms (:func:`plant_spec.plant_from_parameters`
    checks it). Raises :class:`~plant_models.plant_params.PlantConfigError` for a bad ``theta0``.
    """

    def __init__(self, params: PlantParams | None = None, theta0: Sequence[float] | None = None, *,
                 warn: Callable[[str], None] | None = None, step_s: float = P.STEP_S) -> None:
        self.params = PlantParams() if params is None else params
        self._theta0 = _checked_theta0(theta0)
        self.step_s = float(step_s)  # the FMUs' fixed 10 ms, or the HIL emulator's driver tick
        self._warn = _LOG.warning if warn is None else warn
        self._set_constants()
        self.reset()

    # --- set-up ----------------------------------------------------------------------------------

    def _set_constants(self) -> None:
        p = self.params
        n = p.substeps
        h = self.step_s / n
        inertia = np.asarray(p.motor_inertia_kgm2, dtype=float)
        w, zeta = p.servo_bandwidth_rad_s, p.servo_damping_ratio
        self._n, self._h = n, h
        self._inv_n = np.full(P.N_TORQUES, 1.0 / n)
        self._to_mnm = np.full(P.N_TORQUES, 1e3)
        self._kp = inertia * w * w
        self._kd = 2.0 * zeta * w * inertia
        self._kih = self._kp / p.servo_integral_time_s * h
        viscous = p.friction_scale * np.asarray(p.motor_viscous_nms_per_rad, dtype=float)
        # Motor update, backward Euler for the linear servo loop (unsaturated): the servo sees the
        # position and velocity at the end of the substep, theta⁺ = theta + h·w⁺, so
        #   J·(w⁺ − w)/h = Kp·(r − theta − h·w⁺) + Kd·(w_ff − w⁺) + I − b·w⁺ − resist
        #   →  w⁺ = a_free·w + b_free·(servo − resist), servo = Kp·(r − theta) + Kd·w_ff + I,
        # with the servo's torque tau_free = servo − (Kd + Kp·h)·w⁺. Saturated, the torque is
        # fixed instead: w_sat = w⁺ + b_sat·(tau − tau_free) with b_sat = h/(J + h·b).
        self._kd_eff = self._kd + self._kp * h
        free = inertia + h * (viscous + self._kd_eff)
        self._a_free = inertia / free
        self._b_free = h / free
        self._b_sat = h / (inertia + h * viscous)
        self._coulomb = p.friction_scale * np.asarray(p.coulomb_friction_nm, dtype=float)
        # Scalars as full arrays: numpy combines two arrays faster than a Python float and an array.
        ones = np.ones(P.N_TORQUES)
        self._h_arr = h * ones
        self._ones = ones
        self._mu = p.friction_scale * p.tension_friction_coeff * ones
        self._h_presliding = h / p.dahl_presliding_rad * ones
        self._tau_max = p.tau_max_nm * ones
        self._tau_min = -self._tau_max
        # Limits of the command vector [theta_cmd (5), theta_dot_cmd (5)].
        self._cmd_limits = np.concatenate([_MOTOR_BOUNDS_RAD, np.full(P.N_MOTORS, p.theta_dot_cmd_max_rad_s)])
        self._noise_std_mnm = p.tau_noise_scale * np.asarray(p.tau_noise_std_mnm, dtype=float)
        # Tendon side.
        self._tendon_motor = np.asarray(TENDON_MOTOR)
        self._gear = np.asarray(TENDON_GEAR)
        self._kappa = np.asarray(TENDON_KAPPA)
        self._kt = np.asarray(p.tendon_stiffness_nm_per_rad, dtype=float)
        self._kt_gear = self._kt * self._gear
        self._half_gap = 0.5 * p.backlash_scale * np.asarray(p.backlash_rad, dtype=float)
        self._kt_gap = self._kt * self._half_gap
        kq = p.stiffness_scale * np.asarray(p.joint_stiffness_nm_per_rad, dtype=float)
        # E(x) = kq·q·dq/dx with q = 2·asin(u), u = kappa·x: E = kq·kappa·4·asin(u)/sqrt(1 − u²).
        self._e_gain = 4.0 * kq * self._kappa
        self._e_slope_gain = self._e_gain * self._kappa
        self._ones_tendon = np.ones(N_TENDONS)
        self._a = np.asarray(p.joint_damping_nms_per_rad, dtype=float) / h
        # load on motor m = sum over its tendon pairs j of gear_j · F_j  (a (7,) @ (7, 6) product)
        self._reflect = np.zeros((N_TENDONS, P.N_TORQUES))
        self._reflect[np.arange(N_TENDONS), self._tendon_motor] = self._gear

    def reset(self) -> None:
        """Back to rest at ``theta0``, noise generator re-seeded, counters zeroed."""
        theta = np.append(self._theta0, self._theta0[4])  # jaw 2 follows jaw 1
        capstan = theta[self._tendon_motor] * self._gear
        x = self._equilibrium_travel(capstan)
        load = self._elastic(x)[0] @ self._reflect  # at rest the tendons carry the elastic return
        self._th = theta
        self._om = np.zeros(P.N_TORQUES)
        self._integ = load.copy()  # the servo's integral already holds the load: no start transient
        self._z = np.zeros(P.N_TORQUES)
        self._x = x
        self._load = load
        self._prepare_step(x, load)
        self._ref = theta.copy()
        self._last_cmd = self._theta0.copy()
        self._tau_applied = load.copy()
        self._rng = np.random.default_rng(self.params.noise_seed)
        self._noise_row = _NOISE_BLOCK  # draw a block at the first step
        self._tau_meas_mnm = 1e3 * load  # no sample before the first step; report the noise-free load
        self._out = self._output_vector()
        self.rejected_commands = 0
        self.clamped_commands = 0
        self.steps = 0
        self._rejecting = False
        self._clamping = False

    def _equilibrium_travel(self, capstan: np.ndarray) -> np.ndarray:
        """Joint-side travel at rest for capstan travel ``capstan`` (7,): k·dz(c − x) = E(x).

        Inside the play the tendons are slack and the elastic return holds the joint straight
        (x = 0). Outside it, one tendon is loaded, so x solves x = c ∓ gap/2 − E(x)/k, which has a
        single root between 0 and c ∓ gap/2 because E is increasing. Newton's method from x = 0
        converges in a few iterations; 50 is a bound, never reached in practice.
        """
        side = np.sign(capstan) * (np.abs(capstan) > self._half_gap)
        target = capstan - side * self._half_gap  # where x would be with rigid tendons
        x = np.zeros_like(capstan)
        for _ in range(50):
            elastic, stiffness, _ = self._elastic(x)
            residual = self._kt * (target - x) - elastic
            x = np.where(side != 0, x + residual / (self._kt + stiffness), 0.0)
            if np.all(np.abs(residual) <= 1e-15):
                break
        return x

    def _elastic(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Elastic return E(x) (7,) N·m, its slope dE/dx (7,) N·m/rad, and joint angles q(x) (7,) rad.

        With u = kappa·x and r = sqrt(1 − u²): q = 2·asin(u), E = 4·kq·kappa·asin(u)/r and
        dE/dx = 4·kq·kappa²·(1 + u·asin(u)/r)/r².
        """
        u = self._kappa * x
        if np.maximum.reduce(np.abs(u)) > _U_MAX:  # ufunc.reduce: no ndarray.max() wrapper
            u = np.minimum(np.maximum(u, -_U_MAX), _U_MAX)
        ones = self._ones_tendon
        r2 = ones - u * u
        half_q = np.arcsin(u)
        ratio = half_q / np.sqrt(r2)
        return self._e_gain * ratio, self._e_slope_gain * (ones + u * ratio) / r2, half_q + half_q

    def _prepare_step(self, x: np.ndarray, load: np.ndarray) -> None:
        """Joint angles and the constants of the next step at joint travel ``x`` and tendon ``load``.

        The elastic return is linearised about ``x``, E(x') ≈ e_off + slope·x', and the motors'
        friction levels are taken at ``load`` (6,) N·m (it changes by a few % per step).
        """
        elastic, slope, self._joint = self._elastic(x)
        stiff = self._a + slope
        inv_engaged = self._ones_tendon / (stiff + self._kt)
        self._e_off = elastic - slope * x
        self._stiff = stiff
        self._inv_free = self._ones_tendon / stiff
        self._inv_engaged = inv_engaged
        self._gap_shift = self._kt_gap * inv_engaged
        self._friction_level = self._coulomb + self._mu * np.abs(load)

    def _noise_mnm(self) -> np.ndarray:
        """The next torque-noise sample (6,) mN·m. Drawn in blocks of _NOISE_BLOCK steps from the
        seeded generator (one call per block instead of per step); the sequence is fixed by the seed."""
        if self._noise_row == _NOISE_BLOCK:
            self._noise = self._noise_std_mnm * self._rng.standard_normal((_NOISE_BLOCK, P.N_TORQUES))
            self._noise_row = 0
        row = self._noise[self._noise_row]
        self._noise_row += 1
        return row

    # --- stepping --------------------------------------------------------------------------------

    def step(self, theta_cmd: Sequence[float], theta_dot_cmd: Sequence[float], *, valid: bool = True) -> PlantOutputs:
        """Advance exactly one step (``step_s``, 10 ms by default) under the command; return the outputs at its end.

        ``theta_cmd`` (5,) rad: desired motor positions at the end of the step (R, e1, e2, W, j1).
        ``theta_dot_cmd`` (5,) rad/s: velocity feed-forward. ``valid`` false: no command this step,
        hold the last valid one. Non-finite or out-of-range values are handled as the module
        docstring says, never raised. Raises ``ValueError`` only for a wrong shape (a programming error).
        """
        cmd, vel = self._accept(theta_cmd, theta_dot_cmd, valid)
        n = self._n
        kp, kd, kd_eff, kih = self._kp, self._kd, self._kd_eff, self._kih
        tau_min, tau_max = self._tau_min, self._tau_max
        a_free, b_free, b_sat = self._a_free, self._b_free, self._b_sat
        friction, h_pre, h, ones = self._friction_level, self._h_presliding, self._h_arr, self._ones
        a, kt_gear, tmotor, reflect = self._a, self._kt_gear, self._tendon_motor, self._reflect
        # Joint update constants: the elastic return linearised about the joint state at the start
        # of the step, E(x) ≈ e_off + slope·x, so each substep's implicit update is linear per region.
        e_off, stiff, inv_free = self._e_off, self._stiff, self._inv_free
        inv_engaged, gap_shift = self._inv_engaged, self._gap_shift
        ref_step = (cmd - self._ref) * self._inv_n
        kd_ff = kd * vel
        th, om, z, x, load, ref = self._th, self._om, self._z, self._x, self._load, self._ref
        integ = self._integ.copy()  # updated in place below
        tau_sum = np.zeros(P.N_TORQUES)
        for _ in range(n):
            ref = ref + ref_step
            err = ref - th
            resist = friction * z + load  # Dahl friction and tendon load, explicit
            servo = kp * err + kd_ff + integ  # servo torque without its damping term
            om_free = a_free * om + b_free * (servo - resist)  # servo loop implicit, unsaturated
            tau_free = servo - kd_eff * om_free
            tau = np.minimum(np.maximum(tau_free, tau_min), tau_max)
            om = om_free + b_sat * (tau - tau_free)  # = om_free unless saturated
            d = h_pre * om  # displacement over the presliding length
            th = th + h * om
            # The integral takes the end-of-substep error, the one the implicit loop acted on (the
            # start-of-substep error would settle the motor h·velocity ahead of the reference).
            np.add(integ, kih * (ref - th), out=integ, where=tau == tau_free)  # frozen while saturated
            z = (z + d) / (ones + np.abs(d))
            # Joint side: implicit Euler, damping·(x⁺ − x)/h = k·dz(c − x⁺) − E(x⁺); the solution
            # is the median of the slack, pulled and pushed candidates (module docstring).
            rhs = a * x - e_off
            pulled = (rhs + kt_gear * th[tmotor]) * inv_engaged
            x = np.minimum(np.maximum(rhs * inv_free, pulled - gap_shift), pulled + gap_shift)
            load = np.dot(stiff * x - rhs, reflect)  # tendon force F = damping·dx/dt + E(x), reflected
            tau_sum += tau
        self._th, self._om, self._integ, self._z, self._x, self._load, self._ref = th, om, integ, z, x, load, ref
        self._prepare_step(x, load)
        self._tau_applied = tau_sum * self._inv_n
        self._tau_meas_mnm = self._to_mnm * self._tau_applied + self._noise_mnm()
        self.steps += 1
        self._out = self._output_vector()
        return PlantOutputs(vector=self._out)

    def _accept(self, theta_cmd: Sequence[float], theta_dot_cmd: Sequence[float],
                valid: bool) -> tuple[np.ndarray, np.ndarray]:
        """The command actually applied, as (6,) position and velocity arrays (jaw 2 = jaw 1)."""
        both = np.concatenate((theta_cmd, theta_dot_cmd)).astype(float, copy=False)
        if both.shape != (2 * P.N_MOTORS,) or len(theta_cmd) != P.N_MOTORS:
            raise ValueError(f"theta_cmd, theta_dot_cmd: expected shapes ({P.N_MOTORS},), "
                             f"got {np.shape(theta_cmd)} and {np.shape(theta_dot_cmd)}")
        if not valid:
            both = np.concatenate([self._last_cmd, np.zeros(P.N_MOTORS)])
        elif not np.logical_and.reduce(np.isfinite(both)):  # ufunc.reduce: no ndarray.all() wrapper
            self.rejected_commands += 1
            if not self._rejecting:
                self._warn(f"theta_cmd/theta_dot_cmd: expected finite values, got {both[:5].tolist()} / "
                           f"{both[5:].tolist()} at step {self.steps}; holding the last valid position "
                           f"{self._last_cmd.tolist()} rad with zero velocity feed-forward "
                           f"(rejected commands so far: {self.rejected_commands})")
            self._rejecting = True
            both = np.concatenate([self._last_cmd, np.zeros(P.N_MOTORS)])
        else:
            self._rejecting = False
            over = np.abs(both) > self._cmd_limits
            if np.logical_or.reduce(over):  # ufunc.reduce: no ndarray.any() wrapper
                self.clamped_commands += 1
                if not self._clamping:
                    self._warn(self._clamp_message(both, over))
                self._clamping = True
                both = np.minimum(np.maximum(both, -self._cmd_limits), self._cmd_limits)
            else:
                self._clamping = False
            self._last_cmd = both[:P.N_MOTORS]
        motors = both[_COMMAND_TO_MOTORS]
        return motors[:P.N_TORQUES], motors[P.N_TORQUES:]

    def _clamp_message(self, both: np.ndarray, over: np.ndarray) -> str:
        names = [f"theta_cmd_{m}" for m in P.MOTOR_NAMES] + [f"theta_dot_cmd_{m}" for m in P.MOTOR_NAMES]
        units = ["rad"] * P.N_MOTORS + ["rad/s"] * P.N_MOTORS
        parts = [f"{names[i]}: expected within ±{self._cmd_limits[i]:g} {units[i]}, got {both[i]:g}"
                 for i in np.flatnonzero(over)]
        return (f"{'; '.join(parts)} at step {self.steps}; clamped (clamped commands so far: "
                f"{self.clamped_commands}; further clamps in this burst are counted, not logged)")

    # --- outputs ---------------------------------------------------------------------------------

    def _output_vector(self) -> np.ndarray:
        """The (27,) output vector of the current state (OUTPUT_LAYOUT), read-only."""
        q = [self._th[0] / P.ROLL_REDUCTION] + self._joint.tolist()
        out = OUTPUT_LAYOUT.pack({"theta": self._th[:P.N_MOTORS], "theta_dot": self._om[:P.N_MOTORS],
                                  "tau_mnm": self._tau_meas_mnm, "q": q, "tip": tip_from_joints(q)})
        out.flags.writeable = False
        return out

    def outputs(self) -> PlantOutputs:
        """The outputs of the current state (see :class:`PlantOutputs`)."""
        return PlantOutputs(vector=self._out)

    @property
    def theta(self) -> np.ndarray:
        """Measured motor positions (5,) rad: R, e1, e2, W, j1."""
        return self._out[OUTPUT_LAYOUT["theta"]].copy()

    @property
    def theta_dot(self) -> np.ndarray:
        """Measured motor velocities (5,) rad/s."""
        return self._out[OUTPUT_LAYOUT["theta_dot"]].copy()

    @property
    def tau_mnm(self) -> np.ndarray:
        """Measured motor torques (6,) mN·m, TORQUE_NAMES order (applied torque + sensor noise)."""
        return self._out[OUTPUT_LAYOUT["tau_mnm"]].copy()

    @property
    def tau_applied_mnm(self) -> np.ndarray:
        """Noise-free applied servo torques (6,) mN·m, averaged over the last step; |·| ≤ tau_max."""
        return 1e3 * self._tau_applied

    @property
    def q(self) -> np.ndarray:
        """True joint angles (8,) rad, JOINT_NAMES order (roll, then the seven tendon-driven joints)."""
        return self._out[OUTPUT_LAYOUT["q"]].copy()

    @property
    def tip(self) -> np.ndarray:
        """True tip position (3,) m: the nominal forward kinematics of the true joint angles."""
        return self._out[OUTPUT_LAYOUT["tip"]].copy()

    @property
    def joint_travel(self) -> np.ndarray:
        """Joint-side tendon travel x (7,), rad of capstan, TENDON_NAMES order (for diagnostics)."""
        return self._x.copy()

    @property
    def motor_positions(self) -> np.ndarray:
        """All six motor positions (6,) rad, TORQUE_NAMES order (jaw 2 included)."""
        return self._th.copy()


def _checked_theta0(theta0: Sequence[float] | None) -> np.ndarray:
    if theta0 is None:
        return np.zeros(P.N_MOTORS)
    value = np.asarray(theta0, dtype=float)
    if value.shape != (P.N_MOTORS,) or not np.isfinite(value).all() or np.any(np.abs(value) > _MOTOR_BOUNDS_RAD):
        raise PlantConfigError(f"theta0: expected {P.N_MOTORS} finite motor positions within "
                               f"±{list(P.THETA_MAX_RAD)} rad, got {np.asarray(theta0).tolist()}")
    return value
