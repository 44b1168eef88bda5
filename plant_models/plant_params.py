"""Physical parameters of the simulated Micro-IGES drive and tendon transmission.

One frozen, keyword-only dataclass with a default for every field; the comment beside each default
says why it has that value. The paper gives none of these numbers (only the ±4.3 mNm motor limit
and, in Table I, the torque models' RMSE): they are calibrated so that the plant behaves the way
the paper describes its robot. Tracking the eq. (4) circle in T = 30 s with the inverse-kinematics
posture needs about 0.5–1 mNm on the busiest motors (so the paper's 0.5 and 1 mNm torque bounds
bite, as in its Table II). The torque depends mainly on posture (elastic return of the flexible
section) and on velocity (friction), with a small hysteretic remainder. The calibration numbers
are in ``docs/plant-interface.md``.

Units are SI (N·m, rad, s) except the sensor-noise figures, which are in mN·m like the paper's.
Per-motor tuples follow :data:`~plant_models.params.TORQUE_NAMES` (R, e1, e2, W, j1, j2); per-tendon
tuples follow :data:`TENDON_NAMES` (one antagonistic tendon pair per bending joint).

The four scale factors (``friction_scale``, ``backlash_scale``, ``stiffness_scale``,
``tau_noise_scale``) and ``noise_seed`` are the knobs the plant FMU exposes; the rest is the robot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from plant_models.params import N_TORQUES

#: The tendon-driven joints, one antagonistic tendon pair each (the roll is a rigid shaft). The
#: second joint of each elbow ("b") hangs on a capstan geared 1:2 to its motor.
TENDON_NAMES: tuple[str, ...] = ("e1a", "e1b", "e2a", "e2b", "W", "j1", "j2")
N_TENDONS = len(TENDON_NAMES)

#: Torque-sensor noise std per motor, mN·m: the paper's Table I test RMSE, so a learned
#: [theta, theta_dot] model's noise floor sits where the paper's RMSE sits.
PAPER_TABLE1_TEST_RMSE_MNM: tuple[float, ...] = (0.028, 0.065, 0.037, 0.041, 0.048, 0.039)


class PlantConfigError(ValueError):
    """A plant parameter or initial state is invalid; the message names it, its value and what is expected."""


@dataclass(frozen=True, kw_only=True)
class PlantParams:
    """Parameters of :class:`plant_models.transmission.TendonPlant` (SI units unless the name says).

    Raises :class:`PlantConfigError` on construction if a value is out of its range (negative
    friction, a tuple of the wrong length, a non-integer seed, ...).
    """

    # --- knobs (the FMU's parameters) ------------------------------------------------------------
    friction_scale: float = 1.0  # multiplies every friction term (motor viscous and Coulomb, capstan)
    backlash_scale: float = 1.0  # multiplies every backlash gap; 0 gives backlash-free tendons
    stiffness_scale: float = 1.0  # multiplies the flexible section's joint stiffness (posture torque)
    tau_noise_scale: float = 1.0  # multiplies the torque-sensor noise; 0 gives noise-free torques
    noise_seed: int = 0  # seed of the torque-sensor noise (numpy default_rng); same seed, same noise

    # --- torque sensor ---------------------------------------------------------------------------
    tau_noise_std_mnm: tuple[float, ...] = PAPER_TABLE1_TEST_RMSE_MNM  # see the constant's comment

    # --- motors and servo ------------------------------------------------------------------------
    # Rotor + capstan + coupling of a 13 mm class motor (~5e-7 kg·m²); the roll adds the shaft seen
    # through its 20:1 reduction. Small on purpose: 100 rad/s² costs only 0.05 mN·m, the paper's
    # "small accelerations" assumption that lets torque depend on theta and theta_dot alone.
    motor_inertia_kgm2: tuple[float, ...] = (6e-7, 5e-7, 5e-7, 5e-7, 5e-7, 5e-7)
    # Viscous friction, N·m·s/rad, and the Coulomb (Dahl) friction level with unloaded tendons,
    # N·m. The roll turns the whole shaft in its bearings and seals, which rub at a level that
    # hardly depends on speed: 0.1 mN·m Coulomb plus 0.0035 mN·m per rad/s puts the circle's
    # ~8 rad/s roll at ~0.13 mN·m at T = 30 s. The other motors: brushes, bearings and the capstan
    # friction of the pretensioned tendons, ~10 % of the 0.5 mN·m bound. Velocity-proportional
    # torque is kept small on purpose: with the paper's weights the MPC trades Ws·(s_ref − s)²
    # against Wt·|Γ|², so a torque that grows with speed pulls s down; the paper's s̄ ≈ 0.93–0.95
    # at T = 30 s implies its robot's torque was mainly posture-dependent (paper-settings.md). The
    # Coulomb level matters too: the learned model turns it into a steep slope dτ/dθ̇ around rest,
    # which the once-per-step linearization at a standing start reads as "speed costs torque".
    motor_viscous_nms_per_rad: tuple[float, ...] = (3.5e-6, 1.0e-5, 1.0e-5, 1.0e-5, 1.0e-5, 1.0e-5)
    coulomb_friction_nm: tuple[float, ...] = (0.10e-3, 0.05e-3, 0.05e-3, 0.05e-3, 0.04e-3, 0.04e-3)
    # Capstan/sheath friction grows with the tendon load it carries (capstan equation, e^{mu·phi}
    # − 1 ≈ 0.1 for mu ≈ 0.1 over ~1 rad of wrap): friction level += coeff · |tendon load|.
    tension_friction_coeff: float = 0.1
    # Dahl presliding displacement, rad of motor: the friction reaches 63 % of its level 0.05 rad
    # after a reversal. This rounded reversal is the hysteresis a [theta, theta_dot] model misses.
    dahl_presliding_rad: float = 0.05
    # Position servo (PID on motor position, with velocity feed-forward). Gains follow from the
    # inertia: Kp = J·w², Kd = 2·zeta·J·w, Ki = Kp/Ti. 150 rad/s (24 Hz) with zeta 0.9 tracks
    # smooth commands within a few mrad. The integral takes up the elastic load; Ti = 0.2 s keeps
    # the overshoot of an abrupt 1 rad step without feed-forward at 5 % (Ti = 50 ms: 20 %) and
    # leaves the circle's tracking unchanged.
    servo_bandwidth_rad_s: float = 150.0
    servo_damping_ratio: float = 0.9
    servo_integral_time_s: float = 0.2
    # Torque limit of the drive, N·m (paper: ±4.3 mN·m). The servo saturates here.
    tau_max_nm: float = 4.3e-3
    # Velocity feed-forward commands beyond this are clamped (and counted): twice the paper's
    # largest velocity bound (100 rad/s), so a controller within its bounds never hits it.
    theta_dot_cmd_max_rad_s: float = 200.0

    # --- tendons and the flexible section (per tendon pair, TENDON_NAMES order) -----------------
    # Tendon pair stiffness at the capstan, N·m/rad: 2 mN·m/rad stretches the tendons by ~0.35 rad
    # of motor under the 0.7 mN·m wrist load, a joint error of ~0.3°: sheathed polymer/steel
    # tendons are that compliant.
    tendon_stiffness_nm_per_rad: tuple[float, ...] = (2e-3,) * 7
    # Backlash: the full play between capstan and joint-side travel, rad of capstan (gear and
    # termination play). 0.4 rad of motor is ~0.4° of joint, the play of a small tendon drive.
    backlash_rad: tuple[float, ...] = (0.4,) * 7
    # Joint stiffness of the notched flexures (elastic return to straight), N·m/rad at the joint.
    # 0.05 N·m/rad makes the wrist hold ~0.51 mN·m at the path's IK posture (37°), a little more with
    # the capstan friction while moving: the busiest motor sits just above the paper's 0.5 mN·m
    # bound and well under its 1 mN·m bound, the proportion of the paper's Table II (|τ|max 0.50–0.54
    # at 0.5, 0.95–1.0 at 1). A posture that shares the bend over elbows, wrist and jaws holds
    # less. The jaws turn on a pin with a return spring: half as stiff.
    joint_stiffness_nm_per_rad: tuple[float, ...] = (0.05, 0.05, 0.05, 0.05, 0.05, 0.025, 0.025)
    # Damping of the flexible section, N·m·s/rad of capstan travel: a 10 ms time constant against
    # the tendon stiffness, i.e. 0.05 mN·m of viscous load at 2.5 rad/s of joint-side travel.
    joint_damping_nms_per_rad: tuple[float, ...] = (2e-5,) * 7

    # --- integration -----------------------------------------------------------------------------
    # Substeps per 10 ms step (5 ms each): the servo loop, the Dahl state and the joint side are
    # implicit, so this is stable. On the T = 30 s circle, 2 substeps differ from 20 by
    # ≤ 0.001 mN·m (3 % of the sensor noise) once the start transient is over, and by 0.05 mN·m
    # during the first 0.1 s, where the circle's command jumps to 8 rad/s; tracking and step
    # responses agree within 1 mrad (docs/plant-interface.md).
    substeps: int = 2

    def __post_init__(self) -> None:
        _check_scalar("friction_scale", self.friction_scale, lower=0.0)
        _check_scalar("backlash_scale", self.backlash_scale, lower=0.0)
        _check_scalar("stiffness_scale", self.stiffness_scale, lower=0.0)
        _check_scalar("tau_noise_scale", self.tau_noise_scale, lower=0.0)
        _check_int("noise_seed", self.noise_seed, lower=0)
        _check_tuple("tau_noise_std_mnm", self.tau_noise_std_mnm, N_TORQUES, lower=0.0)
        _check_tuple("motor_inertia_kgm2", self.motor_inertia_kgm2, N_TORQUES, lower=0.0, strict=True)
        _check_tuple("motor_viscous_nms_per_rad", self.motor_viscous_nms_per_rad, N_TORQUES, lower=0.0)
        _check_tuple("coulomb_friction_nm", self.coulomb_friction_nm, N_TORQUES, lower=0.0)
        _check_scalar("tension_friction_coeff", self.tension_friction_coeff, lower=0.0)
        _check_scalar("dahl_presliding_rad", self.dahl_presliding_rad, lower=0.0, strict=True)
        _check_scalar("servo_bandwidth_rad_s", self.servo_bandwidth_rad_s, lower=0.0, strict=True)
        _check_scalar("servo_damping_ratio", self.servo_damping_ratio, lower=0.0, strict=True)
        _check_scalar("servo_integral_time_s", self.servo_integral_time_s, lower=0.0, strict=True)
        _check_scalar("tau_max_nm", self.tau_max_nm, lower=0.0, strict=True)
        _check_scalar("theta_dot_cmd_max_rad_s", self.theta_dot_cmd_max_rad_s, lower=0.0, strict=True)
        _check_tuple("tendon_stiffness_nm_per_rad", self.tendon_stiffness_nm_per_rad, N_TENDONS, lower=0.0,
                     strict=True)
        _check_tuple("backlash_rad", self.backlash_rad, N_TENDONS, lower=0.0)
        _check_tuple("joint_stiffness_nm_per_rad", self.joint_stiffness_nm_per_rad, N_TENDONS, lower=0.0)
        # The joint side is massless: without damping its motion inside the backlash is undefined.
        _check_tuple("joint_damping_nms_per_rad", self.joint_damping_nms_per_rad, N_TENDONS, lower=0.0,
                     strict=True)
        _check_int("substeps", self.substeps, lower=1)

    def as_dict(self) -> dict[str, object]:
        """Every field by name (tuples as lists), e.g. for a run's metadata."""
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v) for f in fields(self)}


def _expect(name: str, value: object, expected: str) -> PlantConfigError:
    return PlantConfigError(f"{name}: expected {expected}, got {value!r}")


def _check_scalar(name: str, value: object, *, lower: float, strict: bool = False) -> None:
    relation = ">" if strict else ">="
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise _expect(name, value, f"a finite number {relation} {lower:g}")
    if value < lower or (strict and value == lower):
        raise _expect(name, value, f"a finite number {relation} {lower:g}")


def _check_int(name: str, value: object, *, lower: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < lower:
        raise _expect(name, value, f"an integer >= {lower}")


def _check_tuple(name: str, value: object, length: int, *, lower: float, strict: bool = False) -> None:
    relation = ">" if strict else ">="
    expected = f"a tuple of {length} finite numbers {relation} {lower:g}"
    if not isinstance(value, tuple) or len(value) != length:
        raise _expect(name, value, expected)
    for item in value:
        if isinstance(item, bool) or not isinstance(item, (int, float)) or not math.isfinite(item):
            raise _expect(name, value, expected)
        if item < lower or (strict and item == lower):
            raise _expect(name, value, expected)
