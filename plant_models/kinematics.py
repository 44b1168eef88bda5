"""Nominal kinematics of the Micro-IGES: motor→joint map q = l(theta) and tip position P(theta).

Written once over an array namespace so the same lines evaluate numerically (numpy, batched over
leading axes) and symbolically (casadi SX/MX, for the MPC). A namespace needs ``sin``, ``cos``
and ``arcsin`` (numpy spells it so; :data:`CASADI_OPS` maps casadi's names).

Shapes: ``theta`` is (..., 5) for numpy, a 5-vector (or a list of 5 scalars) for casadi. Joint
angles come back as a list of 8 entries in :data:`~plant_models.params.JOINT_NAMES` order, each of
shape (...); positions as a list ``[x, y, z]`` in metres. The ``*_np`` helpers stack them into
arrays; :func:`tip_position_casadi` builds a casadi column vector.

Not the true robot: the plant (tendon elasticity, backlash, friction) moves its joints away from
this map; the MPC only ever sees this nominal model.
"""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any, Sequence

import numpy as np

from plant_models import params as P
from plant_models.paths.trig import Circle

NUMPY_OPS = SimpleNamespace(sin=np.sin, cos=np.cos, arcsin=np.arcsin)
#: Plain floats (the math module): one posture at a time, several times faster than numpy on
#: 0-d arrays; the inverse kinematics evaluates one posture per step.
MATH_OPS = SimpleNamespace(sin=math.sin, cos=math.cos, arcsin=math.asin)


def _casadi_ops() -> SimpleNamespace:
    import casadi as ca  # only the symbolic path needs casadi

    return SimpleNamespace(sin=ca.sin, cos=ca.cos, arcsin=ca.asin)


def _split(theta: Any) -> list[Any]:
    """The five motor coordinates of ``theta`` as a list (numpy: along the last axis)."""
    if isinstance(theta, np.ndarray):
        if theta.shape[-1] != P.N_MOTORS:
            raise ValueError(f"theta: expected last axis of length {P.N_MOTORS}, got shape {theta.shape}")
        return [theta[..., i] for i in range(P.N_MOTORS)]
    items = [theta[i] for i in range(P.N_MOTORS)]
    return items


def joint_angles(theta: Any, ops: SimpleNamespace = NUMPY_OPS) -> list[Any]:
    """Nominal motor→joint map q = l(theta), 8 joint angles in rad.

    The second jaw motor moves equally with the first (null grip), so both jaws take q_j1.
    """
    t_r, t_e1, t_e2, t_w, t_j = _split(theta)
    q_e1a = 2.0 * ops.arcsin(P.KAPPA_E1 * t_e1)
    q_e1b = 2.0 * ops.arcsin(P.ELBOW_COUPLING * P.KAPPA_E1 * t_e1)
    q_e2a = 2.0 * ops.arcsin(P.KAPPA_E2 * t_e2)
    q_e2b = 2.0 * ops.arcsin(P.ELBOW_COUPLING * P.KAPPA_E2 * t_e2)
    q_w = 2.0 * ops.arcsin(P.KAPPA_W * t_w)
    q_j = 2.0 * ops.arcsin(P.KAPPA_J * t_j)
    return [t_r / P.ROLL_REDUCTION, q_e1a, q_e1b, q_e2a, q_e2b, q_w, q_j, q_j]


def joint_rates(theta: Any, ops: SimpleNamespace = NUMPY_OPS) -> list[Any]:
    """dq_i/dtheta for each joint (the map is diagonal per motor), same layout as joint_angles.

    d/dθ [2·asin(kθ)] = 2k / sqrt(1 − (kθ)²) = 2k / cos(asin(kθ)) = 2k / cos(q/2).
    """
    q = joint_angles(theta, ops)
    kappas = (P.KAPPA_E1, P.ELBOW_COUPLING * P.KAPPA_E1, P.KAPPA_E2, P.ELBOW_COUPLING * P.KAPPA_E2,
              P.KAPPA_W, P.KAPPA_J, P.KAPPA_J)
    rates = [2.0 * k / ops.cos(qi / 2.0) for k, qi in zip(kappas, q[1:])]
    return [1.0 / P.ROLL_REDUCTION + 0.0 * q[0]] + rates


# Joint axes of the chain in the local frame: roll about z, pitch about y, yaw about x.
_CHAIN_AXES = ("z", "y", "y", "x", "x", "y", "x")
# Link length that follows each joint of the chain (the jaw joint is the mean of both jaws).
_CHAIN_LINKS = (0.0, P.ELBOW_LINK_M, P.ELBOW_LINK_M, P.ELBOW_LINK_M, P.ELBOW_LINK_M,
                P.WRIST_LINK_M, P.JAW_LENGTH_M)


def _rot(axis: str, angle: Any, ops: SimpleNamespace) -> list[list[Any]]:
    c, s = ops.cos(angle), ops.sin(angle)
    z, o = 0.0 * c, 0.0 * c + 1.0  # shaped like the angle, so numpy batches broadcast
    if axis == "x":
        return [[o, z, z], [z, c, -s], [z, s, c]]
    if axis == "y":
        return [[c, z, s], [z, o, z], [-s, z, c]]
    return [[c, -s, z], [s, c, z], [z, z, o]]


def _matmul(a: list[list[Any]], b: list[list[Any]]) -> list[list[Any]]:
    return [[a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j] for j in range(3)] for i in range(3)]


def _chain(theta: Any, ops: SimpleNamespace) -> tuple[list[Any], list[list[Any]], list[list[list[Any]]]]:
    """Tip position, joint origins and joint-frame rotations along the chain (7 chain joints)."""
    return _chain_from_joints(joint_angles(theta, ops), ops)


def _chain_from_joints(q: Sequence[Any], ops: SimpleNamespace
                       ) -> tuple[list[Any], list[list[Any]], list[list[list[Any]]]]:
    """The chain of :func:`_chain` for given joint angles ``q`` (8, JOINT_NAMES order)."""
    chain_q = list(q[:6]) + [(q[6] + q[7]) / 2.0]
    rot = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    pos: list[Any] = [0.0, 0.0, 0.0]
    origins, frames = [], []
    for axis, angle, link in zip(_CHAIN_AXES, chain_q, _CHAIN_LINKS):
        rot = _matmul(rot, _rot(axis, angle, ops))
        origins.append(list(pos))
        frames.append(rot)
        pos = [pos[i] + rot[i][2] * link for i in range(3)]
    return pos, origins, frames


def tip_position(theta: Any, ops: SimpleNamespace = NUMPY_OPS) -> list[Any]:
    """Nominal tip position P(theta) = [x, y, z] in m."""
    return _chain(theta, ops)[0]


def tip_position_from_joints(q: Sequence[Any], ops: SimpleNamespace = NUMPY_OPS) -> list[Any]:
    """Forward kinematics of given joint angles: ``q`` (8 entries, JOINT_NAMES order, rad) → [x, y, z] m.

    For joints that do not follow the nominal map, e.g. the plant's true joints (tendon stretch and
    backlash make the two joints of an elbow, and the two jaws, differ from l(theta)). With
    ``ops`` from the :mod:`math` module it evaluates plain floats, the fastest path per sample.
    """
    return _chain_from_joints(q, ops)[0]


_AXIS_COLUMN = {"x": 0, "y": 1, "z": 2}


def tip_jacobian(theta: Any, ops: SimpleNamespace = NUMPY_OPS) -> list[list[Any]]:
    """Analytic dP/dtheta as a 3×5 nested list: geometric Jacobian of the chain times dq/dtheta.

    Column of a revolute joint = axis × (tip − joint origin); the jaw joint is the mean of two
    jaws that both follow motor j1, so its rate is the j1 rate.
    """
    return _jacobian_of_chain(theta, _chain(theta, ops), ops)


def _jacobian_of_chain(theta: Any, chain: tuple[list[Any], list[list[Any]], list[list[list[Any]]]],
                       ops: SimpleNamespace) -> list[list[Any]]:
    """:func:`tip_jacobian` from the chain :func:`_chain` gave for ``theta`` (its tip, origins and frames)."""
    tip, origins, frames = chain
    rates = joint_rates(theta, ops)
    # Chain joint -> (motor index, dq/dtheta): roll, e1a, e1b, e2a, e2b, W, jaw.
    chain_motor = (0, 1, 1, 2, 2, 3, 4)
    chain_rate = rates[:6] + [rates[6]]
    jac = [[0.0 * tip[0] for _ in range(P.N_MOTORS)] for _ in range(3)]
    for axis, origin, frame, motor, rate in zip(_CHAIN_AXES, origins, frames, chain_motor, chain_rate):
        a = [frame[i][_AXIS_COLUMN[axis]] for i in range(3)]
        r = [tip[i] - origin[i] for i in range(3)]
        cross = [a[1] * r[2] - a[2] * r[1], a[2] * r[0] - a[0] * r[2], a[0] * r[1] - a[1] * r[0]]
        for i in range(3):
            jac[i][motor] = jac[i][motor] + cross[i] * rate
    return jac


# --- numpy conveniences -------------------------------------------------------------------------

def joint_angles_np(theta: np.ndarray) -> np.ndarray:
    """(..., 5) motor positions → (..., 8) nominal joint angles, rad."""
    return np.stack(np.broadcast_arrays(*joint_angles(np.asarray(theta, dtype=float))), axis=-1)


def _one_posture(theta: np.ndarray) -> list[float] | None:
    """The five floats of a single finite posture (the math module's path), else None (numpy's:
    batches, and NaN where a bend leaves asin's domain, where math raises)."""
    if theta.shape != (P.N_MOTORS,) or not np.all(np.isfinite(theta)):
        return None
    return [float(v) for v in theta]


def tip_position_np(theta: np.ndarray) -> np.ndarray:
    """(..., 5) motor positions → (..., 3) nominal tip positions, m."""
    theta = np.asarray(theta, dtype=float)
    one = _one_posture(theta)
    if one is not None:
        try:
            return np.array(tip_position(one, MATH_OPS))
        except ValueError:  # a bend past asin's domain: numpy's NaN below
            pass
    return np.stack(np.broadcast_arrays(*tip_position(theta)), axis=-1)


def tip_and_jacobian_np(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(tip_position_np(theta), tip_jacobian_np(theta)) of one posture (5,), from one pass along
    the chain (the inverse kinematics needs both at every step); the same numbers as the two calls."""
    theta = np.asarray(theta, dtype=float)
    one = _one_posture(theta)
    if one is not None:
        try:
            chain = _chain(one, MATH_OPS)
            return np.array(chain[0]), np.array(_jacobian_of_chain(one, chain, MATH_OPS))
        except (ValueError, ZeroDivisionError):  # as tip_jacobian_np: numpy's NaN below
            pass
    return tip_position_np(theta), tip_jacobian_np(theta)


def tip_jacobian_np(theta: np.ndarray) -> np.ndarray:
    """(..., 5) motor positions → (..., 3, 5) analytic dP/dtheta, m/rad."""
    theta = np.asarray(theta, dtype=float)
    one = _one_posture(theta)
    if one is not None:
        try:
            return np.array(tip_jacobian(one, MATH_OPS))
        except (ValueError, ZeroDivisionError):  # asin's domain, or a bend at its limit (cos(q/2) = 0)
            pass
    jac = tip_jacobian(theta)
    rows = [np.stack(np.broadcast_arrays(*row), axis=-1) for row in jac]
    return np.stack(rows, axis=-2)


def motor_positions_from_joints(q_main: np.ndarray) -> np.ndarray:
    """Inverse of the nominal map for the five independent joints [R, e1a, e2a, W, j1] → theta.

    theta = sin(q/2)/kappa for the bending joints (exact inverse of q = 2·asin(kappa·theta)).
    """
    q_main = np.asarray(q_main, dtype=float)
    kappas = np.array([P.KAPPA_E1, P.KAPPA_E2, P.KAPPA_W, P.KAPPA_J])
    out = np.empty_like(q_main)
    out[..., 0] = q_main[..., 0] * P.ROLL_REDUCTION
    out[..., 1:] = np.sin(q_main[..., 1:] / 2.0) / kappas
    return out


# --- casadi -------------------------------------------------------------------------------------

CASADI_OPS: SimpleNamespace | None = None


def casadi_ops() -> SimpleNamespace:
    """The casadi namespace for the generic functions (imported on first use)."""
    global CASADI_OPS
    if CASADI_OPS is None:
        CASADI_OPS = _casadi_ops()
    return CASADI_OPS


def tip_position_casadi(theta: Any) -> Any:
    """P(theta) as a casadi 3×1 expression of a casadi 5-vector ``theta``."""
    import casadi as ca

    return ca.vertcat(*tip_position(theta, casadi_ops()))


def tip_position_function() -> Any:
    """casadi.Function ``P(theta[5]) -> p[3]`` (SX), for code that wants a callable."""
    import casadi as ca

    theta = ca.SX.sym("theta", P.N_MOTORS)
    return ca.Function("tip_position", [theta], [tip_position_casadi(theta)], ["theta"], ["p"])


# --- path and inverse kinematics ---------------------------------------------------------------

def path_point(xi: Any, radius_m: float = P.PATH_RADIUS_M, z_m: float = P.PATH_Z_M,
               alpha_f_rad: float = P.PATH_ALPHA_F_RAD) -> np.ndarray:
    """The paper's path, eq. (4): P_d(xi) = [r cos(alpha_f xi), r sin(alpha_f xi), z], shape (..., 3)
    (:class:`plant_models.paths.trig.Circle`, where paths are defined)."""
    return Circle(radius_m, z_m, alpha_f_rad).point(xi)


class InverseKinematicsError(ValueError):
    """The target is not reached inside the motor bounds; ``residual_m``: how far from it the search ended."""

    def __init__(self, message: str, residual_m: float = math.nan) -> None:
        super().__init__(message)
        self.residual_m = residual_m


def inverse_kinematics(target_m: Sequence[float], theta_guess: Sequence[float] | None = None, *,
                       posture_gain: float = 0.5, damping: float = 1e-8, tol_m: float = 1e-9,
                       max_iter: int = 300, bound_fraction: float = 0.95) -> np.ndarray:
    """Motor positions that put the nominal tip at ``target_m`` (m), near ``theta_guess``.

    Damped least squares on the analytic Jacobian, with the pull toward the guess applied only in
    the Jacobian's null space (the two redundant directions), so it never biases the reached
    point. Motors are scaled by their bounds so the damping treats them alike, and held within
    ``bound_fraction`` of their bounds. Raises :class:`InverseKinematicsError` naming the target
    and the residual if the target is not reached.
    """
    target = np.asarray(target_m, dtype=float)
    scale = np.asarray(P.THETA_MAX_RAD)
    bounds = bound_fraction * scale
    guess = np.zeros(P.N_MOTORS) if theta_guess is None else np.asarray(theta_guess, dtype=float)
    theta = np.clip(guess, -bounds, bounds)
    err = target - tip_position_np(theta)
    for _ in range(max_iter):
        tip, jac = tip_and_jacobian_np(theta)
        err = target - tip
        if np.linalg.norm(err) < tol_m:
            return theta
        jac = jac * scale
        pinv = jac.T @ np.linalg.inv(jac @ jac.T + damping * np.eye(3))
        # Exact projector (undamped pseudo-inverse): a damped one would leak the posture pull
        # into the task directions and stall convergence near the straight pose.
        null = np.eye(P.N_MOTORS) - np.linalg.pinv(jac) @ jac
        dz = pinv @ err - posture_gain * null @ ((theta - guess) / scale)
        theta = np.clip(theta + dz * scale, -bounds, bounds)
    raise InverseKinematicsError(
        f"target_m: expected a point reachable within {bound_fraction:.0%} of the motor bounds, "
        f"got {target.tolist()} (residual {np.linalg.norm(err):.3g} m after {max_iter} iterations)",
        residual_m=float(np.linalg.norm(err)))
