"""The controller's check of a solver's answer, as one casadi function (compiled to C when possible).

For an answer z = (a, s, sigma / SIGMA_SCALE) of the condensed QP it computes the rollout from the
step's initial state (positions, velocities, path parameter), the linearized torques (eq. 3) at
the planned states, and the largest violation of each constraint family:

    box:    a outside [a_min, a_max], s outside [0, 1], a negative slack;
    motion: the viable set V at every planned state (bounds and braking rows, see safety.py);
    torque: Gamma − sigma > tau_max or Gamma + sigma < tau_min.

The same quantities in numpy took ~30 calls of 2-10 µs each per step; here they are one call.
The caller rejects non-finite answers before the call and non-finite results after it (C's fmax
ignores NaN, so a NaN never shows up in the worst values).
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from fmu_controller.compiled_function import CompiledVectorFunction
from fmu_controller.mpc_config import MpcConfig
from fmu_controller.mpc_problem import NM, NT, SIGMA_SCALE, condensing_matrices, decision_layout
from plant_models.layout import Layout

#: Inputs after the answer z, with their sizes: the step's state and torque linearization, then
#: the bounds (constant per controller).
STEP_INPUTS: tuple[tuple[str, int], ...] = (("theta0", NM), ("v0", NM), ("xi0", 1), ("tau0", NT), ("mp", NT * NM),
                                             ("mv", NT * NM))
BOUND_INPUTS: tuple[tuple[str, int], ...] = (("theta_min", NM), ("theta_max", NM), ("v_min", NM), ("v_max", NM),
                                              ("a_min", NM), ("a_max", NM), ("c_up", NM), ("c_low", NM),
                                              ("tau_min", NT), ("tau_max", NT), ("xi_rate", 1))
_BOUNDS = Layout(BOUND_INPUTS)


@functools.lru_cache(maxsize=8)
def input_layout(n: int) -> Layout:
    """The check's input: the answer z (12·n), then STEP_INPUTS and BOUND_INPUTS."""
    return Layout([("z", 12 * n), *STEP_INPUTS, *BOUND_INPUTS])


@functools.lru_cache(maxsize=8)
def output_layout(n: int) -> Layout:
    """The check's output: the rollout, the linearized torques and the worst violations."""
    return Layout([("theta", (n, NM)), ("v", (n, NM)), ("s", (n,)), ("xi", (n,)), ("tau", (n, NT)),
                   ("worst", (3,))])


def input_buffer(config: MpcConfig, n: int) -> np.ndarray:
    """A zero input vector of horizon ``n`` with the config's bounds (BOUND_INPUTS) written in."""
    c_up, c_low = config.braking_gains_s()
    bounds = {"theta_min": config.theta_min_rad, "theta_max": config.theta_max_rad,
              "v_min": config.theta_dot_min_rad_s, "v_max": config.theta_dot_max_rad_s,
              "a_min": config.theta_ddot_min_rad_s2, "a_max": config.theta_ddot_max_rad_s2, "c_up": c_up,
              "c_low": c_low, "tau_min": config.tau_min_mnm, "tau_max": config.tau_max_mnm,
              "xi_rate": config.dt_s / config.path_period_s}
    layout = input_layout(n)
    buf = np.zeros(layout.size)
    buf[layout.span(BOUND_INPUTS[0][0], BOUND_INPUTS[-1][0])] = _BOUNDS.pack(bounds)
    return buf


@functools.lru_cache(maxsize=8)
def answer_check_function(n: int, dt: float) -> Any:
    """casadi Function ``mpc_answer_check(q) -> out`` for horizon n (layouts above)."""
    import casadi as ca

    layout = input_layout(n)
    q = ca.SX.sym("q", layout.size)
    g = layout.parts(q)
    z = decision_layout(n).parts(g["z"])
    c_theta, c_v, c_xi = (ca.DM(c) for c in condensing_matrices(n, dt))
    a = ca.reshape(z["a"], NM, n)  # column k: stage k
    s = z["s"]
    sigma = ca.reshape(z["sigma"] * SIGMA_SCALE, NT, n)
    steps = ca.DM(dt * np.arange(1, n + 1)).T
    theta = ca.repmat(g["theta0"], 1, n) + ca.mtimes(g["v0"], steps) + ca.mtimes(a, c_theta.T)
    v = ca.repmat(g["v0"], 1, n) + ca.mtimes(a, c_v.T)
    s_clip = ca.fmin(ca.fmax(s, 0.0), 1.0)
    xi = ca.fmin(g["xi0"] + g["xi_rate"] * ca.mtimes(c_xi, s_clip), 1.0)
    mp, mv = ca.reshape(g["mp"], NT, NM), ca.reshape(g["mv"], NT, NM)
    tau = ca.repmat(g["tau0"], 1, n) + ca.mtimes(mp, theta - ca.repmat(g["theta0"], 1, n)) \
        + ca.mtimes(mv, v - ca.repmat(g["v0"], 1, n))
    rep = lambda vec: ca.repmat(vec, 1, n)  # noqa: E731 - per-stage repetition
    box = ca.vertcat(ca.vec(a - rep(g["a_max"])), ca.vec(rep(g["a_min"]) - a), -s, s - 1.0, -ca.vec(sigma))
    motion = ca.vertcat(ca.vec(rep(g["theta_min"]) - theta), ca.vec(theta - rep(g["theta_max"])),
                        ca.vec(rep(g["v_min"]) - v), ca.vec(v - rep(g["v_max"])),
                        ca.vec(theta + rep(g["c_up"]) * v - rep(g["theta_max"])),
                        ca.vec(rep(g["theta_min"]) - (theta + rep(g["c_low"]) * v)))
    torque = ca.vertcat(ca.vec(tau - sigma - rep(g["tau_max"])), ca.vec(rep(g["tau_min"]) - tau - sigma))
    worst = ca.vertcat(ca.mmax(box), ca.mmax(motion), ca.mmax(torque))
    out = ca.vertcat(ca.vec(theta), ca.vec(v), s_clip, xi, ca.vec(tau), worst)
    return ca.Function("mpc_answer_check", [q], [ca.densify(out)], ["q"], ["out"])


def compiled_answer_check(n: int, dt: float) -> CompiledVectorFunction:
    """:func:`answer_check_function` compiled (bundled, cached, or compiled now with a message)."""
    return CompiledVectorFunction(answer_check_function(n, dt), label=f"the answer check of horizon N = {n}")
