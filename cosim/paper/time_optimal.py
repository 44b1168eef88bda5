"""The shortest time in which the robot can traverse a path: time-optimal path parameterization.

Given a joint path θ(s), s in [0, 1] (sampled on a grid), and per-motor bounds |θ̇| <= v and
|θ̈| <= a, find the fastest s(t) from rest at s = 0 to s = 1 (:func:`time_optimal`). With
x = ṡ² and u = s̈ on each grid interval, θ̇ = θ' ṡ and θ̈ = θ'' x + θ' u, so every bound is
linear in (x, u), and x_{i+1} = x_i + 2 Δs u_i is exact for a constant u. This is the
reachability form of TOPP-RA (Pham & Pham, IEEE T-RO 2018): a backward pass finds the largest
x_i from which s = 1 can still be reached inside the bounds (a 2-variable LP per grid point,
solved here by its vertices), a forward pass takes the largest u_i that stays inside those sets.
The time is Σ 2 Δs / (√x_i + √x_{i+1}), exact for a constant u per interval.

:func:`paper_test_min_time` applies it to a Table II test: the path is the posture the controller
holds (its inverse-kinematics posture table along eq. (4), :func:`fmu_controller.mpc_build.posture_table`),
the bounds are the test's. The position bounds hold along that posture by construction (checked).
The run may end at any speed (``stop_when = "controller.xi >= 1"``), so the end is free.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass

import numpy as np

from cosim.core.errors import ConfigError

#: Feasibility tolerance of the vertex LP, relative to the constraint's scale.
_TOL = 1e-9


@dataclass(frozen=True, kw_only=True)
class TimeOptimalProfile:
    """The fastest traversal: ``x`` = ṡ² at each grid point (1/s²), ``u`` = s̈ per interval
    (1/s²), ``t_s`` the time at each grid point (s); ``T_s`` = t_s[-1]."""

    s: np.ndarray
    x: np.ndarray
    u: np.ndarray
    t_s: np.ndarray

    @property
    def T_s(self) -> float:
        return float(self.t_s[-1])


def _lp2_max(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray | None:
    """argmax c·z subject to a z <= b (z in R², a bounded polygon), by its vertices; None if empty."""
    best, best_val = None, -math.inf
    for i, j in itertools.combinations(range(len(b)), 2):
        m = a[[i, j]]
        det = m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0]
        if abs(det) < 1e-14:
            continue
        z = np.linalg.solve(m, b[[i, j]])
        if np.all(a @ z <= b + _TOL * (1.0 + np.abs(b))) and c @ z > best_val:
            best, best_val = z, float(c @ z)
    return best


def _stage_rows(dq: np.ndarray, ddq: np.ndarray, a_max: np.ndarray, x_cap: float) -> tuple[np.ndarray, np.ndarray]:
    """Rows (on z = (x, u)) and right-hand sides of the bounds at one grid point:
    ±(θ'' x + θ' u) <= a, 0 <= x <= x_cap."""
    rows = np.vstack([np.column_stack([ddq, dq]), -np.column_stack([ddq, dq]), [[-1.0, 0.0]], [[1.0, 0.0]]])
    rhs = np.concatenate([a_max, a_max, [0.0], [x_cap]])
    return rows, rhs


def time_optimal(s: np.ndarray, dq: np.ndarray, ddq: np.ndarray, v_max: np.ndarray, a_max: np.ndarray, *,
                 end_at_rest: bool = False) -> TimeOptimalProfile:
    """The time-optimal profile along a sampled path, from rest at s[0].

    Args:
        s: (M+1,) increasing grid over the path parameter.
        dq, ddq: (M+1, n) dθ/ds and d²θ/ds² at the grid points.
        v_max, a_max: (n,) or scalar bounds |θ̇| <= v_max, |θ̈| <= a_max (> 0).
        end_at_rest: stop at s[-1] (else any speed there).

    Raises:
        ConfigError: bad shapes or bounds, or a path that cannot be traversed inside them.
    """
    s, dq, ddq = np.asarray(s, float), np.atleast_2d(np.asarray(dq, float)), np.atleast_2d(np.asarray(ddq, float))
    n = dq.shape[1]
    v_max, a_max = np.broadcast_to(np.asarray(v_max, float), (n,)), np.broadcast_to(np.asarray(a_max, float), (n,))
    if s.ndim != 1 or len(s) < 2 or np.any(np.diff(s) <= 0) or dq.shape != (len(s), n) or ddq.shape != dq.shape:
        raise ConfigError(f"s, dq, ddq: expected an increasing grid of M+1 >= 2 points and (M+1, n) derivatives, "
                          f"got shapes {s.shape}, {dq.shape}, {ddq.shape}")
    if not (np.all(v_max > 0) and np.all(a_max > 0) and np.all(np.isfinite(v_max)) and np.all(np.isfinite(a_max))):
        raise ConfigError(f"v_max, a_max: expected positive finite bounds, got {v_max.tolist()}, {a_max.tolist()}")
    ds = np.diff(s)
    with np.errstate(divide="ignore"):
        x_cap = np.min(np.where(dq != 0.0, (v_max / np.abs(dq)) ** 2, np.inf), axis=1)
    x_cap = np.minimum(x_cap, 1e12)  # a point where no motor moves: bounded only by its neighbours
    k_max = _controllable(dq, ddq, a_max, x_cap, ds, end_at_rest)
    x, u = _forward(dq, ddq, a_max, x_cap, ds, k_max)
    with np.errstate(divide="ignore"):
        dt = 2.0 * ds / (np.sqrt(x[:-1]) + np.sqrt(x[1:]))
    if not np.all(np.isfinite(dt)):
        raise ConfigError("path: expected a path the motors can traverse inside the bounds, got one where the "
                          f"speed must stay 0 (at s = {float(s[np.argmax(~np.isfinite(dt))]):.4g})")
    return TimeOptimalProfile(s=s, x=x, u=u, t_s=np.concatenate([[0.0], np.cumsum(dt)]))


def _controllable(dq, ddq, a_max, x_cap, ds, end_at_rest: bool) -> np.ndarray:
    """Backward pass: k_max[i], the largest x_i from which s = 1 is reachable inside the bounds."""
    m = len(ds)
    k_max = np.empty(m + 1)
    k_max[m] = 0.0 if end_at_rest else x_cap[m]
    for i in range(m - 1, -1, -1):
        rows, rhs = _stage_rows(dq[i], ddq[i], a_max, x_cap[i])
        # x_{i+1} = x + 2 ds u inside [0, k_max[i+1]]
        rows = np.vstack([rows, [[1.0, 2.0 * ds[i]]], [[-1.0, -2.0 * ds[i]]]])
        rhs = np.concatenate([rhs, [k_max[i + 1], 0.0]])
        z = _lp2_max(rows, rhs, np.array([1.0, 0.0]))
        if z is None:
            raise ConfigError(f"path: expected a path the motors can traverse inside the bounds, got none at grid "
                              f"point {i} of {m}")
        k_max[i] = max(z[0], 0.0)
    return k_max


def _forward(dq, ddq, a_max, x_cap, ds, k_max) -> tuple[np.ndarray, np.ndarray]:
    """Forward pass from rest: the largest u_i keeping x_{i+1} in [0, k_max[i+1]]."""
    m = len(ds)
    x, u = np.zeros(m + 1), np.zeros(m)
    for i in range(m):
        lo, hi = -x[i] / (2.0 * ds[i]), (k_max[i + 1] - x[i]) / (2.0 * ds[i])
        for j in range(len(a_max)):  # -a <= ddq x + dq u <= a
            if dq[i, j] != 0.0:
                b1, b2 = (-a_max[j] - ddq[i, j] * x[i]) / dq[i, j], (a_max[j] - ddq[i, j] * x[i]) / dq[i, j]
                lo, hi = max(lo, min(b1, b2)), min(hi, max(b1, b2))
        u[i] = hi if hi >= lo else lo  # lo > hi only by rounding: x[i] is inside the controllable set
        x[i + 1] = min(max(x[i] + 2.0 * ds[i] * u[i], 0.0), k_max[i + 1])
    return x, u


def table_derivatives(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(s, dθ/ds, d²θ/ds²) of a path sampled uniformly over s in [0, 1], shape (G, n), by
    second-order finite differences (one-sided at the ends)."""
    theta = np.asarray(theta, float)
    s = np.linspace(0.0, 1.0, theta.shape[0])
    dq = np.gradient(theta, s, axis=0, edge_order=2)
    return s, dq, np.gradient(dq, s, axis=0, edge_order=2)


@functools.lru_cache(maxsize=16)
def paper_test_min_time(vel_bound_rad_s: float, acc_bound_rad_s2: float) -> float:
    """T_min of a Table II test (s): the fastest traversal of the paper's path (eq. 4) along the
    posture the controller holds, inside the test's velocity and acceleration bounds."""
    from fmu_controller.mpc_build import posture_table
    from plant_models import params as P
    from plant_models.paths.trig import Circle

    table = posture_table(Circle(P.PATH_RADIUS_M, P.PATH_Z_M, P.PATH_ALPHA_F_RAD))
    if np.any(np.abs(table) > np.asarray(P.THETA_MAX_RAD)):
        raise ConfigError("posture table: expected every point inside the motor position bounds")
    s, dq, ddq = table_derivatives(table)
    return time_optimal(s, dq, ddq, vel_bound_rad_s, acc_bound_rad_s2).T_s
