"""The shortest time over every joint path that keeps the tip on the path: T_min over the redundancy.

The robot has 5 motors for a 3-D tip position, so the posture table (:mod:`cosim.paper.time_optimal`
times the path along it) is one of a 2-D family of joint paths θ(ξ) with the nominal tip on
P_d(ξ). :func:`free_time_optimal` searches that family too: a direct transcription on a uniform
grid ξ_0..ξ_K, solved by IPOPT through casadi. Its variables are the knot postures θ_k (5), the
knot velocities ω_k (5, rad/s) and the interval durations h_k (s); the motion between knots has a
constant acceleration, so

    θ_{k+1} - θ_k = h_k (ω_k + ω_{k+1}) / 2,    α_k = (ω_{k+1} - ω_k) / h_k,

exactly. The bounds are then exact for the continuous motion, not only at the knots: the velocity is
linear on each interval, so |ω_k| <= v at the knots bounds it everywhere, and the acceleration is
α_k on the whole interval, bounded as |ω_{k+1} - ω_k| <= a h_k (linear, no division by h_k). The
tip is on the path at the knots, FK(θ_k) = P_d(ξ_k) (:func:`plant_models.kinematics.tip_position`);
between them it is off by the interpolation error, which the tests measure. The motor positions
stay inside ``THETA_MAX_RAD``; the motion starts at rest at the start posture
(:func:`plant_models.paths.reach.start_posture`) and ends at any speed, as a Table II run does.
The time is Σ h_k.

The problem is nonconvex (the forward kinematics), so the answer is a local optimum: the one
IPOPT reaches from the initial guess, by default the posture table timed by its TOPP profile
(:func:`cosim.paper.time_optimal.time_optimal`): a point of time T_min, feasible up to the
finite differences the TOPP takes its derivatives by, so a solve that improves on it ends below
T_min. Other starts (other redundancy resolutions, ``theta_guess``) may end in other optima. A
solve that IPOPT does not report converged raises :class:`FreeTimeOptimalError`, never a number.
:func:`min_time_on_task` is the same transcription for any task map (the tests give it ones
whose answer is known in closed form).
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass

import numpy as np

from cosim.core.errors import ConfigError, CosimError
from cosim.paper.time_optimal import table_derivatives, time_optimal

#: Grid intervals of :func:`paper_test_min_time_free`: the posture table's 161 points, so the
#: initial guess is the table the controller holds, not a resampling of it (80 to 320 intervals
#: move the time by under 0.6 %, about as much as the local optima from other starts differ).
PAPER_INTERVALS = 160
#: IPOPT's tolerances: the optimality and the constraint violation (rad, rad/s, mm of tip).
_IPOPT_TOL = 1e-9
_MAX_ITER = 3000


class FreeTimeOptimalError(CosimError):
    """IPOPT did not converge: the message names its return status and the grid."""


@dataclass(frozen=True, kw_only=True)
class FreeTimeOptimal:
    """The fastest motion found: knots at ``xi`` (K+1,), postures ``theta`` (K+1, 5) rad, knot
    velocities ``omega`` (K+1, 5) rad/s, interval durations ``h_s`` (K,) s; ``solve_s`` the
    wall time of the solve (s), ``iterations`` IPOPT's."""

    xi: np.ndarray
    theta: np.ndarray
    omega: np.ndarray
    h_s: np.ndarray
    solve_s: float
    iterations: int

    @property
    def t_s(self) -> np.ndarray:
        """(K+1,) time at each knot, s."""
        return np.concatenate([[0.0], np.cumsum(self.h_s)])

    @property
    def T_s(self) -> float:
        return float(np.sum(self.h_s))

    def sample(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(θ, ξ) at times ``t_s`` (...) in [0, T]: the constant-acceleration motion between the
        knots (rad, (..., 5)) and ξ linear in time on each interval (the knot's path parameter)."""
        t_s = np.clip(np.asarray(t_s, float), 0.0, self.T_s)
        k = np.clip(np.searchsorted(self.t_s, t_s, side="right") - 1, 0, len(self.h_s) - 1)
        tau = (t_s - self.t_s[k])[..., None]
        acc = (self.omega[k + 1] - self.omega[k]) / self.h_s[k][..., None]
        theta = self.theta[k] + self.omega[k] * tau + 0.5 * acc * tau ** 2
        return theta, self.xi[k] + (self.xi[k + 1] - self.xi[k]) * tau[..., 0] / self.h_s[k]


def topp_guess(theta: np.ndarray, v_max: np.ndarray, a_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(ω (K+1, 5) rad/s, h (K,) s): the TOPP profile along the joint path ``theta`` (K+1, 5),
    sampled uniformly over ξ, as knot velocities and interval durations."""
    s, dq, ddq = table_derivatives(theta)
    prof = time_optimal(s, dq, ddq, v_max, a_max)
    return dq * np.sqrt(prof.x)[:, None], np.diff(prof.t_s)


def _joint_path(theta_guess) -> np.ndarray:
    """``theta_guess`` as a (K+1, n) float array, K >= 2; ConfigError otherwise."""
    guess = np.asarray(theta_guess, float)
    if guess.ndim != 2 or guess.shape[0] < 3 or guess.shape[1] < 1:
        raise ConfigError(f"theta_guess: expected a (K+1, n) joint path with K >= 2, got shape {guess.shape}")
    return guess


def _check_inputs(guess: np.ndarray, targets: np.ndarray, v_max: np.ndarray, a_max: np.ndarray) -> None:
    if targets.ndim != 2 or targets.shape[0] != guess.shape[0]:
        raise ConfigError(f"targets: expected one row per knot ({guess.shape[0]}), got shape {targets.shape}")
    if not (np.all(v_max > 0) and np.all(a_max > 0) and np.all(np.isfinite(v_max)) and np.all(np.isfinite(a_max))):
        raise ConfigError(f"v_max, a_max: expected positive finite bounds, got {v_max.tolist()}, {a_max.tolist()}")


def _transcription(task, targets: np.ndarray, v_max: np.ndarray, a_max: np.ndarray, theta_max: np.ndarray,
                   theta_start: np.ndarray):
    """The NLP of the module docstring over z = [θ_0..θ_K, ω_0..ω_K, h_0..h_{K-1}]: (nlp dict,
    bounds lbx, ubx, lbg, ubg). θ_0 is pinned to ``theta_start`` and ω_0 to 0 by their bounds."""
    import casadi as ca

    n, k = len(v_max), targets.shape[0] - 1
    th, om, h = ca.SX.sym("theta", n, k + 1), ca.SX.sym("omega", n, k + 1), ca.SX.sym("h", 1, k)
    on_task = task.map(k)(th[:, 1:]) - targets[1:].T
    pos = th[:, 1:] - th[:, :-1] - 0.5 * (om[:, :-1] + om[:, 1:]) * ca.repmat(h, n, 1)
    dom = om[:, 1:] - om[:, :-1]
    ah = ca.DM(a_max.reshape(n, 1)) @ h
    g = ca.vertcat(ca.vec(on_task), ca.vec(pos), ca.vec(dom - ah), ca.vec(dom + ah))
    m, eq = n * k, targets.shape[1] * k + n * k
    lbg = np.concatenate([np.zeros(eq), np.full(m, -np.inf), np.zeros(m)])
    ubg = np.concatenate([np.zeros(eq), np.zeros(m), np.full(m, np.inf)])
    lb_th, ub_th = np.tile(-theta_max, (k + 1, 1)), np.tile(theta_max, (k + 1, 1))
    lb_th[0] = ub_th[0] = theta_start
    lb_om, ub_om = np.tile(-v_max, (k + 1, 1)), np.tile(v_max, (k + 1, 1))
    lb_om[0] = ub_om[0] = 0.0
    z = ca.vertcat(ca.vec(th), ca.vec(om), ca.vec(h))
    lbx = np.concatenate([lb_th.ravel(), lb_om.ravel(), np.zeros(k)])
    ubx = np.concatenate([ub_th.ravel(), ub_om.ravel(), np.full(k, np.inf)])
    return {"x": z, "f": ca.sum2(h), "g": g}, lbx, ubx, lbg, ubg


def min_time_on_task(task, targets, theta_guess, v_max, a_max, theta_max) -> FreeTimeOptimal:
    """The fastest motion found (module docstring) whose task ``task(θ_k)`` equals ``targets[k]``
    at each knot k >= 1, from rest at ``theta_guess[0]``, with |θ| <= theta_max (rad),
    |θ̇| <= v_max (rad/s), |θ̈| <= a_max (rad/s²), each a scalar or (n,).

    Args:
        task: casadi Function of an n-vector θ to an m-vector (the tip, for the robot).
        targets: (K+1, m) the task at the knots of a uniform ξ grid over [0, 1]; row 0 is where
            ``theta_guess[0]`` already is.
        theta_guess: (K+1, n) joint path on the task to start from, timed by its TOPP profile.

    Raises:
        ConfigError: bad bounds or shapes. FreeTimeOptimalError: IPOPT did not converge.
    """
    import casadi as ca

    guess, targets = _joint_path(theta_guess), np.asarray(targets, float)
    n = guess.shape[1]
    v_max, a_max, theta_max = (np.broadcast_to(np.asarray(b, float), (n,)).copy() for b in (v_max, a_max, theta_max))
    _check_inputs(guess, targets, v_max, a_max)
    k = guess.shape[0] - 1
    omega0, h0 = topp_guess(guess, v_max, a_max)
    nlp, lbx, ubx, lbg, ubg = _transcription(task, targets, v_max, a_max, theta_max, guess[0])
    solver = ca.nlpsol("min_time_on_task", "ipopt", nlp, {
        "print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.tol": _IPOPT_TOL,
        "ipopt.constr_viol_tol": _IPOPT_TOL, "ipopt.max_iter": _MAX_ITER})
    x0 = np.concatenate([guess.ravel(), omega0.ravel(), h0])  # the order of z: knot after knot
    started = time.perf_counter()
    sol = solver(x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    stats = solver.stats()
    if not stats["success"]:
        raise FreeTimeOptimalError(f"IPOPT: expected a converged solve on {k} intervals, got status "
                                   f"{stats['return_status']!r} after {stats['iter_count']} iterations")
    z = np.asarray(sol["x"]).ravel()
    z.setflags(write=False)  # the paper's solutions are cached and shared: read only
    nk = n * (k + 1)
    return FreeTimeOptimal(xi=np.linspace(0.0, 1.0, k + 1), theta=z[:nk].reshape(k + 1, n),
                           omega=z[nk:2 * nk].reshape(k + 1, n), h_s=z[2 * nk:],
                           solve_s=time.perf_counter() - started, iterations=int(stats["iter_count"]))


def free_time_optimal(path, v_max, a_max, *, theta_guess: np.ndarray | None = None,
                      intervals: int = PAPER_INTERVALS) -> FreeTimeOptimal:
    """The fastest motion found with the robot's nominal tip on ``path`` (a
    :class:`~plant_models.paths.base.TipPath`) at the knots, inside |θ̇| <= v_max (rad/s),
    |θ̈| <= a_max (rad/s²), scalars or (5,), and the motor position bounds (:func:`min_time_on_task`).

    Args:
        theta_guess: (K+1, 5) joint path on the uniform ξ grid to start from, its tip on the path
            (another redundancy resolution); default the posture table of K+1 points. Its first
            row is the start posture the motion is pinned to.
        intervals: K, the grid intervals (used only without ``theta_guess``).
    """
    import casadi as ca

    from plant_models import kinematics as Kin
    from plant_models import params as P
    from plant_models.paths.reach import posture_table

    if isinstance(intervals, bool) or not isinstance(intervals, int) or intervals < 2:
        raise ConfigError(f"intervals: expected an integer >= 2, got {intervals!r}")
    guess = _joint_path(posture_table(path, intervals + 1) if theta_guess is None else theta_guess)
    theta = ca.SX.sym("theta", P.N_MOTORS)
    # the tip in mm, so its residual is on the scale of the other constraints (rad, rad/s)
    tip_mm = ca.Function("tip_mm", [theta], [1e3 * Kin.tip_position_casadi(theta)])
    targets = 1e3 * path.point(np.linspace(0.0, 1.0, guess.shape[0]))
    return min_time_on_task(tip_mm, targets, guess, v_max, a_max, np.asarray(P.THETA_MAX_RAD, float))


@functools.lru_cache(maxsize=16)
def paper_test_free_solution(vel_bound_rad_s: float, acc_bound_rad_s2: float) -> FreeTimeOptimal:
    """:func:`free_time_optimal` of the paper's path (eq. 4) inside a Table II test's bounds, from
    the posture table the controller holds (cached: one solve per bound pair)."""
    from plant_models import params as P
    from plant_models.paths.trig import Circle

    return free_time_optimal(Circle(P.PATH_RADIUS_M, P.PATH_Z_M, P.PATH_ALPHA_F_RAD), vel_bound_rad_s,
                             acc_bound_rad_s2)


def paper_test_min_time_free(vel_bound_rad_s: float, acc_bound_rad_s2: float) -> float:
    """T_min_free of a Table II test (s): the least time found over every joint path that keeps the
    nominal tip on the paper's path, inside the test's bounds (a local optimum, module docstring)."""
    return paper_test_free_solution(vel_bound_rad_s, acc_bound_rad_s2).T_s
