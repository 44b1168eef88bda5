"""A posture that puts the nominal tip on a target, searched from several starts.

:func:`plant_models.kinematics.inverse_kinematics` is a local search: from a start far from any
answer it can end at a posture where the motor bounds or a singular Jacobian hold it (from the
straight tool, a target off the x and y axes at a radius below 10 mm is often not found). This
module tries starts in a fixed order until one reaches the target:

1. the given start (the previous posture along a path, else the straight tool), as before;
2. continuation: from the previous posture, the same search in :data:`CONTINUATION_STEPS` steps
   along the straight line from where the previous posture's tip is to the target (only with a
   previous posture);
3. the previous posture pulled each of :data:`PULL_FRACTIONS` of the way toward the straight tool
   (only with a previous posture): the pull toward the previous posture lets the redundant motors drift
   along a path, and one that has drifted to its bound holds the search there; from a little inside
   it the search finds a posture near the previous one (a small step in the table, where the roll
   seeds could find a posture of another branch);
4. the roll seeds. The roll turns the whole tool about z (P(theta_R + G phi, ...) = Rz(phi) P(theta)),
   so a target at angle phi = atan2(y, x) and radius rho is the target [rho, 0, z] turned by phi.
   Each row of :data:`SEED_BENDS` (the four bending motors as fractions of their bounds) is tried
   for [rho, 0, z]; a posture found there is turned by phi (its roll chosen nearest the previous
   posture's roll, inside the bounds) and polished on the target itself.

Every start is one search with :func:`inverse_kinematics`'s defaults. The native controller runs
the same starts in the same order (fmu_controller/native/nm_kinematics.c, nm_reach_posture).

A target is shown out of reach only when it is farther from the tool's base (the roll joint, at
the origin) than the tool is long (:data:`TOOL_LENGTH_M`); otherwise a failure says how many
starts were tried and how close the closest came.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from plant_models import kinematics as K
from plant_models import params as P

#: The length of the chain from the roll joint (at the origin) to the tip, m: no tip is farther.
TOOL_LENGTH_M = 4 * P.ELBOW_LINK_M + P.WRIST_LINK_M + P.JAW_LENGTH_M
#: The steps of the continuation from the previous posture's tip to the target (start 2).
CONTINUATION_STEPS = 8
#: How far the starts 3 pull the previous posture toward the straight tool, in order.
PULL_FRACTIONS: tuple[float, ...] = (0.05, 0.2, 0.5)
#: Starts for the target turned onto +x: (e1, e2, W, j1) as fractions of their bounds, roll 0.
#: The straight tool first; then bends toward +x (e1 and W positive move the tip to +x), an
#: S-bend for targets near the axis, and bends with the out-of-plane motors (e2, j1) too, each
#: with its mirror in y (e2 and j1 negated): tips of random postures inside the bounds that the
#: in-plane starts miss are reached from these.
SEED_BENDS: tuple[tuple[float, float, float, float], ...] = (
    (0.0, 0.0, 0.0, 0.0),
    (0.3, 0.0, 0.6, 0.0),
    (0.6, 0.0, 0.3, 0.0),
    (-0.3, 0.0, 0.9, 0.0),
    (0.7, -0.6, 0.7, -0.6),
    (0.7, 0.6, 0.7, 0.6),
    (-0.2, -0.1, 0.4, 0.3),
    (-0.2, 0.1, 0.4, -0.3),
)
#: The most starts a target gets (given start, continuation, pulled-in previous posture, each seed).
MAX_STARTS = 2 + len(PULL_FRACTIONS) + len(SEED_BENDS)
_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class PostureSearch:
    """The outcome of :func:`reach_posture`: ``theta`` (5,) rad, or None if no start reached the
    target; ``starts``: the searches run; ``closest_m``: the smallest distance from the target at
    which a search ended (0 when reached to the tolerance); ``beyond_tool``: the target is farther
    from the base than the tool is long (out of reach, shown)."""

    theta: np.ndarray | None
    starts: int
    closest_m: float
    beyond_tool: bool = False


def turned_roll(theta_r: float, phi_rad: float, reference_r: float) -> float:
    """The roll motor position theta_r + G (phi + 2 pi k) (rad), k making the roll nearest
    ``reference_r`` (the previous posture's roll motor, or 0) and inside 95 % of its bound."""
    g = P.ROLL_REDUCTION
    k = math.floor((reference_r - theta_r - g * phi_rad) / (g * _TWO_PI) + 0.5)
    roll = theta_r + g * (phi_rad + _TWO_PI * k)
    bound = 0.95 * P.THETA_MAX_RAD[0]
    # A turn is G * 2 pi = 126 rad, the bound 266 rad: turning back lands inside.
    while roll > bound:
        roll = roll - g * _TWO_PI
    while roll < -bound:
        roll = roll + g * _TWO_PI
    return roll


def _search(target: np.ndarray, guess: np.ndarray | None) -> tuple[np.ndarray | None, float]:
    try:
        return K.inverse_kinematics(target, guess), 0.0
    except K.InverseKinematicsError as exc:
        return None, exc.residual_m


def _continued(target: np.ndarray, previous: np.ndarray) -> tuple[np.ndarray | None, float]:
    """Start 2: the previous posture carried to the target in CONTINUATION_STEPS straight steps;
    on failure, how far from the target the failing step ended at most (its residual plus the
    rest of the way)."""
    start = K.tip_position_np(previous)
    theta: np.ndarray | None = previous
    for j in range(1, CONTINUATION_STEPS + 1):
        point = start + (target - start) * (j / CONTINUATION_STEPS)
        theta, residual = _search(point, theta)
        if theta is None:
            return None, residual + float(np.linalg.norm(target - point))
    return theta, 0.0


def reach_posture(target_m: np.ndarray, previous: np.ndarray | None = None) -> PostureSearch:
    """A posture (rad) whose nominal tip is on ``target_m`` (m) within the IK's tolerance, from the
    starts of the module docstring in order; ``previous``: the posture at the path's point before."""
    target = np.asarray(target_m, dtype=float)
    theta, closest = _search(target, previous)
    starts = 1
    if theta is not None:
        return PostureSearch(theta, starts, 0.0)
    if not np.all(np.isfinite(target)):
        return PostureSearch(None, starts, closest)
    if math.hypot(math.hypot(target[0], target[1]), target[2]) > TOOL_LENGTH_M:
        return PostureSearch(None, starts, closest, beyond_tool=True)
    if previous is not None:
        theta, residual = _continued(target, np.asarray(previous, dtype=float))
        starts += 1
        if theta is not None:
            return PostureSearch(theta, starts, 0.0)
        closest = min(closest, residual)
        for pull in PULL_FRACTIONS:
            theta, residual = _search(target, (1.0 - pull) * np.asarray(previous, dtype=float))
            starts += 1
            if theta is not None:
                return PostureSearch(theta, starts, 0.0)
            closest = min(closest, residual)
    phi = math.atan2(target[1], target[0])
    radial = np.array([math.hypot(target[0], target[1]), 0.0, target[2]])
    reference_r = 0.0 if previous is None else float(previous[0])
    bounds = np.asarray(P.THETA_MAX_RAD)
    for bends in SEED_BENDS:
        seed = np.concatenate([[0.0], np.asarray(bends) * bounds[1:]])
        starts += 1
        found, residual = _search(radial, seed)
        if found is None:
            closest = min(closest, residual)
            continue
        turned = found.copy()
        turned[0] = turned_roll(float(found[0]), phi, reference_r)
        theta, residual = _search(target, turned)
        if theta is not None:
            return PostureSearch(theta, starts, 0.0)
        closest = min(closest, residual)
    return PostureSearch(None, starts, closest)
