"""The paper's data-acquisition protocol (section IV-A, Fig. 3) as a motor command schedule.

The tool tip visits 55 points of the 15 mm circle at z = PATH_Z_M (eq. 4's circle, one loop). At
each point it holds the posture found by inverse kinematics (continued from the previous point's
posture, so the redundant directions move smoothly), and excites every one of the 2^5 on/off
combinations of the five motor-driven joints [roll, elbow 1, elbow 2, wrist pitch, jaw] with a 5°
sinusoid of the joint angle, mapped to motor commands through the nominal motor↔joint map.

Our deviations from the paper, and why:

- Frequency. 17442 samples at 10 ms over 55 × 32 combinations leave ~10 samples (0.1 s) per
  combination, i.e. a 10 Hz sinusoid: motor velocities of hundreds of rad/s (the wrist needs
  ~5.6 rad of motor for 5° of joint). We excite at ``frequency_hz`` = 0.4 Hz, one period per
  combination (2.5 s), which keeps every commanded motor velocity below ~20 rad/s (the range the
  controller works in), then keep a seeded random subset of ``n_samples`` = 17442 samples of the
  collected record, the paper's count. Random rather than strided: a stride commensurate with
  the period would sample every combination at the same few phases.
- Smoothness. Each combination's sinusoid is shaped by a C² envelope that ramps in over the
  first quarter period and out over the last (quintic smoothstep ramps, 1 in between). The
  envelope is 1 at the sinusoid's peaks (t = T/4, 3T/4), so the joint amplitude is exactly 5°,
  and every window starts and ends at the point's posture at rest: consecutive combinations
  join without a velocity or acceleration step. Moves between points (and from home to the
  first point) are minimum-jerk (quintic) profiles in motor space. Measured peaks with the
  defaults: 18.3 rad/s and 104 rad/s² (jaw motor).

Record length with the defaults: approach 8 s (home to the first point's posture: ~40 rad of
wrist motor, 9.5 rad/s peak), then per point 32 × 2.5 s of excitation, with 1 s moves between
points: 800 + 55·32·250 + 54·100 = 446 200 steps of 10 ms (4462 s), of which 17442 are kept.

The schedule is written as a CSV the master's schedule component plays (``time_s`` then
``theta_cmd_<m> [rad]`` and ``theta_dot_cmd_<m> [rad/s]`` columns, names per
:mod:`plant_models.contract`); :func:`collect` runs it through the master on the plant FMU and
saves the data set for :mod:`fmu_controller.torque_training`.
"""

from __future__ import annotations

import itertools
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cosim.core.errors import ConfigError
from plant_models import kinematics as K
from plant_models import params as P

log = logging.getLogger(__name__)

#: The joints the protocol excites, one per motor: indices into kinematics.JOINT_NAMES order
#: [R, e1a, e1b, e2a, e2b, W, j1, j2] of the independent joint each motor drives.
EXCITED_JOINTS: tuple[str, ...] = ("R", "e1a", "e2a", "W", "j1")
_MAIN_JOINT_INDEX = [P.JOINT_NAMES.index(j) for j in EXCITED_JOINTS]
N_COMBINATIONS = 2 ** P.N_MOTORS
#: The paper's sample count (section IV-A).
PAPER_SAMPLES = 17442

CMD_COLUMNS: tuple[str, ...] = tuple(f"theta_cmd_{m}" for m in P.MOTOR_NAMES)
CMD_DOT_COLUMNS: tuple[str, ...] = tuple(f"theta_dot_cmd_{m}" for m in P.MOTOR_NAMES)


@dataclass(frozen=True, kw_only=True)
class ExcitationConfig:
    """Parameters of the acquisition protocol (defaults: the paper's, with the deviations above).

    n_points: points on the circle. radius_m, z_m: the circle. amplitude_rad: joint amplitude.
    frequency_hz: excitation frequency; one period per combination, a whole number of steps.
    combinations: which joint on/off masks to excite (bit i = joint i moving), default all 32.
    move_s / approach_s: duration of a move between neighbouring points / from home to the first.
    step_s: sampling step (fixed by the project). n_samples: size of the random subset kept.
    """

    n_points: int = 55
    radius_m: float = P.PATH_RADIUS_M
    z_m: float = P.PATH_Z_M
    amplitude_rad: float = math.radians(5.0)
    frequency_hz: float = 0.4
    combinations: tuple[int, ...] = tuple(range(N_COMBINATIONS))
    move_s: float = 1.0
    approach_s: float = 8.0
    step_s: float = P.STEP_S
    n_samples: int = PAPER_SAMPLES

    def __post_init__(self) -> None:
        if not isinstance(self.n_points, int) or self.n_points < 1:
            raise ConfigError(f"n_points: expected a positive integer, got {self.n_points!r}")
        for name in ("radius_m", "z_m", "amplitude_rad", "frequency_hz", "move_s", "approach_s", "step_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"{name}: expected a finite number > 0, got {value!r}")
        if abs(self.step_s - P.STEP_S) > 1e-12:
            raise ConfigError(f"step_s: expected the project step {P.STEP_S} s, got {self.step_s!r}")
        if self.amplitude_rad > math.radians(20.0):
            raise ConfigError(f"amplitude_rad: expected at most 20° (0.349 rad), got {self.amplitude_rad!r}")
        steps = 1.0 / (self.frequency_hz * self.step_s)
        if abs(steps - round(steps)) > 1e-6 or round(steps) < 8:
            raise ConfigError(f"frequency_hz: expected a period of a whole number (>= 8) of {self.step_s} s "
                              f"steps, got {self.frequency_hz!r} Hz ({steps:.4g} steps)")
        for name in ("move_s", "approach_s"):
            steps = getattr(self, name) / self.step_s
            if abs(steps - round(steps)) > 1e-6 or round(steps) < 2:
                raise ConfigError(f"{name}: expected a whole number (>= 2) of {self.step_s} s steps, "
                                  f"got {getattr(self, name)!r}")
        combos = tuple(self.combinations)
        if not combos or len(set(combos)) != len(combos) or any(
                not isinstance(c, int) or not 0 <= c < N_COMBINATIONS for c in combos):
            raise ConfigError(f"combinations: expected distinct integers in [0, {N_COMBINATIONS}), got {combos!r}")
        if not isinstance(self.n_samples, int) or self.n_samples < 1:
            raise ConfigError(f"n_samples: expected a positive integer, got {self.n_samples!r}")

    @property
    def period_steps(self) -> int:
        return int(round(1.0 / (self.frequency_hz * self.step_s)))

    @property
    def move_steps(self) -> int:
        return int(round(self.move_s / self.step_s))

    @property
    def approach_steps(self) -> int:
        return int(round(self.approach_s / self.step_s))

    @property
    def total_steps(self) -> int:
        """Rows of the schedule: approach + points × combinations × period + moves between points."""
        return (self.approach_steps + self.n_points * len(self.combinations) * self.period_steps
                + (self.n_points - 1) * self.move_steps)


@dataclass(frozen=True, kw_only=True, eq=False)
class Excitation:
    """The command schedule, one row per 10 ms step (t_k = k·step_s).

    time_s (K,); theta_cmd (K, 5) rad; theta_dot_cmd (K, 5) rad/s (exact derivative of
    theta_cmd); q_cmd (K, 5) commanded main joint angles [R, e1a, e2a, W, j1] rad; point (K,) the
    point index (-1 while moving); combination (K,) the joint mask (-1 while moving); targets
    (n_points, 3) m and postures (n_points, 5) rad of the points; config.
    """

    time_s: np.ndarray
    theta_cmd: np.ndarray
    theta_dot_cmd: np.ndarray
    q_cmd: np.ndarray
    point: np.ndarray
    combination: np.ndarray
    targets_m: np.ndarray
    postures_rad: np.ndarray
    config: ExcitationConfig

    def subsample_indices(self, seed: int) -> np.ndarray:
        """Sorted, seeded random choice of config.n_samples distinct rows (all rows if fewer)."""
        k = self.time_s.shape[0]
        if self.config.n_samples >= k:
            return np.arange(k)
        return np.sort(np.random.default_rng(seed).choice(k, size=self.config.n_samples, replace=False))


def _postures(config: ExcitationConfig) -> tuple[np.ndarray, np.ndarray]:
    """Circle targets (n, 3) and IK postures (n, 5), each solved from the previous posture."""
    xi = np.arange(config.n_points) / config.n_points
    targets = K.path_point(xi, radius_m=config.radius_m, z_m=config.z_m, alpha_f_rad=2.0 * math.pi)
    postures = np.empty((config.n_points, P.N_MOTORS))
    guess = np.zeros(P.N_MOTORS)
    for i, target in enumerate(targets):
        guess = K.inverse_kinematics(target, guess)
        postures[i] = guess
    return targets, postures


def _min_jerk(a: np.ndarray, b: np.ndarray, steps: int, step_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Quintic a -> b over `steps` rows at s = 0 .. (steps-1)/steps (b is the next segment's first row)."""
    s = np.arange(steps) / steps
    shape = 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5
    dshape = (30 * s ** 2 - 60 * s ** 3 + 30 * s ** 4) / (steps * step_s)
    return a + np.outer(shape, b - a), np.outer(dshape, b - a)


def _envelope(phase: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """C² window over one period, phase = omega·t in [0, 2π): value and d/dphase.

    A quintic smoothstep (6s⁵ − 15s⁴ + 10s³, zero first and second derivative at both ends) ramps
    in over the first quarter period and out over the last, 1 in between. At the quarter points
    the sinusoid peaks, so the window reaches the full amplitude there; the window and the
    product sin·window are C² everywhere, so commanded accelerations never jump.
    """
    quarter = 0.5 * math.pi
    falling = np.where(phase > 3.0 * quarter, (2.0 * math.pi - phase) / quarter, 1.0)
    s = np.where(phase < quarter, phase / quarter, falling)
    sign = np.where(phase > 3.0 * quarter, -1.0, 1.0)  # ds/dphase = sign / quarter in the ramps
    ramp = (phase < quarter) | (phase > 3.0 * quarter)
    e = 6 * s ** 5 - 15 * s ** 4 + 10 * s ** 3
    de = np.where(ramp, sign * (30 * s ** 4 - 60 * s ** 3 + 30 * s ** 2) / quarter, 0.0)
    return e, de


def _motor_from_joint(q_main: np.ndarray, q_dot_main: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nominal map of the main joints to motor positions and velocities (exact derivative)."""
    theta = K.motor_positions_from_joints(q_main)
    kappas = np.array([P.KAPPA_E1, P.KAPPA_E2, P.KAPPA_W, P.KAPPA_J])
    dtheta_dq = np.empty_like(q_main)
    dtheta_dq[..., 0] = P.ROLL_REDUCTION
    dtheta_dq[..., 1:] = np.cos(q_main[..., 1:] / 2.0) / (2.0 * kappas)  # d/dq [sin(q/2)/kappa]
    return theta, dtheta_dq * q_dot_main


def build_excitation(config: ExcitationConfig = ExcitationConfig()) -> Excitation:
    """The full command schedule of the protocol (see the module docstring).

    Raises :class:`~plant_models.kinematics.InverseKinematicsError` if a circle point is not
    reachable, and ConfigError if a commanded motor position leaves the motor bounds.
    """
    targets, postures = _postures(config)
    dt = config.step_s
    omega = 2.0 * math.pi * config.frequency_hz
    n_per = config.period_steps
    phase = omega * np.arange(n_per) * dt
    env, denv = _envelope(phase)
    wave = np.sin(phase) * env  # joint offset / amplitude
    dwave = omega * (np.cos(phase) * env + np.sin(phase) * denv)  # d/dt

    thetas, theta_dots, qs, pts, combos = [], [], [], [], []

    def add_move(a: np.ndarray, b: np.ndarray, steps: int) -> None:
        th, thd = _min_jerk(a, b, steps, dt)
        thetas.append(th)
        theta_dots.append(thd)
        qs.append(K.joint_angles_np(th)[:, _MAIN_JOINT_INDEX])
        pts.append(np.full(steps, -1))
        combos.append(np.full(steps, -1))

    add_move(np.zeros(P.N_MOTORS), postures[0], config.approach_steps)
    for i, posture in enumerate(postures):
        if i > 0:
            add_move(postures[i - 1], posture, config.move_steps)
        q0 = K.joint_angles_np(posture)[_MAIN_JOINT_INDEX]
        for combo in config.combinations:
            mask = np.array([(combo >> j) & 1 for j in range(P.N_MOTORS)], dtype=float)
            q = q0 + config.amplitude_rad * np.outer(wave, mask)
            q_dot = config.amplitude_rad * np.outer(dwave, mask)
            th, thd = _motor_from_joint(q, q_dot)
            thetas.append(th)
            theta_dots.append(thd)
            qs.append(q)
            pts.append(np.full(n_per, i))
            combos.append(np.full(n_per, combo))

    theta_cmd = np.concatenate(thetas)
    bounds = np.asarray(P.THETA_MAX_RAD)
    over = np.abs(theta_cmd) > bounds
    if over.any():
        m = int(np.nonzero(over.any(axis=0))[0][0])
        raise ConfigError(f"excitation: expected every commanded position within ±{bounds[m]} rad for motor "
                          f"{P.MOTOR_NAMES[m]}, got {float(np.abs(theta_cmd[:, m]).max()):.4g} rad")
    k = theta_cmd.shape[0]
    return Excitation(time_s=np.arange(k) * dt, theta_cmd=theta_cmd, theta_dot_cmd=np.concatenate(theta_dots),
                      q_cmd=np.concatenate(qs), point=np.concatenate(pts), combination=np.concatenate(combos),
                      targets_m=targets, postures_rad=postures, config=config)


def write_schedule_csv(excitation: Excitation, path: str | Path) -> Path:
    """Write the schedule as CSV: ``time_s``, ``theta_cmd_<m> [rad]``, ``theta_dot_cmd_<m> [rad/s]``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    header = ",".join(["time_s"] + [f"{c} [rad]" for c in CMD_COLUMNS] + [f"{c} [rad/s]" for c in CMD_DOT_COLUMNS])
    table = np.column_stack([excitation.time_s, excitation.theta_cmd, excitation.theta_dot_cmd])
    # 12 significant digits: positions up to 280 rad keep 1e-9 rad resolution.
    np.savetxt(path, table, delimiter=",", header=header, comments="", fmt="%.12g")
    return path


def plot_excitation(excitation: Excitation, path: str | Path, *, max_points: int = 20000) -> Path:
    """Fig. 3-style plot: commanded position of each motor (rad) over time, one panel per motor."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    stride = max(1, excitation.time_s.shape[0] // max_points)
    t = excitation.time_s[::stride]
    fig, axes = plt.subplots(P.N_MOTORS, 1, sharex=True, figsize=(9, 9))
    labels = {"R": "roll", "e1": "elbow 1", "e2": "elbow 2", "W": "wrist", "j1": "jaw 1"}
    for m, ax in enumerate(axes):
        ax.plot(t, excitation.theta_cmd[::stride, m], lw=0.5)
        ax.set_ylabel(f"{labels[P.MOTOR_NAMES[m]]} [rad]")
        ax.grid(True, lw=0.3)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(f"Motor excitation: {excitation.config.n_points} points × "
                 f"{len(excitation.config.combinations)} joint combinations, "
                 f"{math.degrees(excitation.config.amplitude_rad):.0f}° at {excitation.config.frequency_hz} Hz")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
