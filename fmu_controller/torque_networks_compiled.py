"""The six torque networks as compiled code, weights passed as data: one library per architecture.

:class:`~fmu_controller.torque_model.TorqueModel` evaluates the networks with numpy, where every
call costs 1-5 µs on the shared machine whatever the array size: its single-point ``linearize``
takes ~50 µs and ``evaluate`` at the plan's 10 points ~90 µs (measured), about a quarter of an
MPC step. The same arithmetic as C: 8 µs and 31 µs. Each function is a casadi Function (the
reference, and the interpreted fallback without a compiler) run as hand-written C loops, which
the compiler vectorises over the plan's points, where casadi's generated scalar code is 2.5x
slower.

The network weights are an *input* of the generated functions, not constants folded into the
code: the library depends only on the architecture (hidden sizes H1, H2, and for the plan the
horizon), so the one shipped in TendonMpc.fmu serves every model trained with the default
architecture, and retraining needs no compiler. The weights are written once into the input
buffer (:class:`CompiledTorqueNetworks`); each call writes only the state.

Layout of the weight vector (:func:`weight_vector`): per network n, the layer-1 matrix with the
input normalisation folded in (H1×10, row-major) and its bias, layer 2 (H2×H1, row-major) and
bias, the output row w3 (H2) and bias b3; then tau_max. The folded layer 1 is the numpy model's
own, so both evaluate the same sums (they differ only in summation order: < 1e-13 measured).
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import numpy as np

from fmu_controller.compiled_function import CompiledVectorFunction
from fmu_controller.torque_model import N_INPUTS, N_OUTPUTS, TorqueModel
from plant_models import params as P

NX = N_INPUTS
NMOT = P.N_MOTORS
#: The plan's loops over points vectorise at -O3 (no -march: the library ships in the FMU and runs
#: on any x86-64, with an AVX2 copy picked at load, see torque_common.h; no -ffast-math: NaN must
#: stay NaN). -fno-trapping-math lets act's clamp vectorise: it changes no result, only which
#: floating-point flags an operation may raise. Measured for 10 points: -O1 43 µs, -O3 29 µs;
#: with act's own exp 14.7 µs, and 9.3 µs in the AVX2 copy (glibc's exp: 16 µs).
PLAN_FLAGS: tuple[str, ...] = ("-O3", "-fno-trapping-math", "-fPIC", "-shared")


def weight_count(h1: int, h2: int) -> int:
    """Length of the weight vector of six networks 10 -> h1 -> h2 -> 1 (plus tau_max)."""
    return N_OUTPUTS * (h1 * NX + h1 + h2 * h1 + h2 + h2 + 1) + 1


def weight_vector(model: TorqueModel) -> np.ndarray:
    """The model's weights in the layout of the generated functions (module docstring)."""
    l1_w, l1_b = model.folded_layer1()  # normalisation folded in: the numpy model's own layer 1
    chunks = []
    for n in range(N_OUTPUTS):
        chunks += [l1_w[n].ravel(), l1_b[n], model.w2[n].ravel(), model.b2[n], model.w3[n], model.b3[n:n + 1]]
    chunks.append([model.tau_max_mnm])
    return np.concatenate(chunks)


def _unpack(w: Any, h1: int, h2: int) -> tuple[list[tuple[Any, ...]], Any]:
    """Per-network (W1, b1, W2, b2, w3, b3) casadi views of the weight vector ``w``, and tau_max."""
    import casadi as ca

    nets, start = [], 0

    def take(rows: int, cols: int) -> Any:
        nonlocal start
        block = w[start:start + rows * cols]
        start += rows * cols
        return ca.reshape(block, cols, rows).T if cols > 1 else block  # row-major blocks

    for _ in range(N_OUTPUTS):
        nets.append((take(h1, NX), take(h1, 1), take(h2, h1), take(h2, 1), take(h2, 1), take(1, 1)))
    return nets, w[start]


def _tanh(x: Any) -> Any:
    """tanh through exp, the numpy model's form for large arrays (within 3e-16 of tanh): libm's
    tanh costs ~30 ns here, exp a third of that, and the plan's 10 points take 2400 of them.
    NaN stays NaN, +-inf gives +-1."""
    import casadi as ca

    t = ca.exp(-2.0 * ca.fabs(x))
    return ca.sign(x) * ((1.0 - t) / (1.0 + t))


def _forward(w: Any, x: Any, h1: int, h2: int) -> tuple[list[tuple[Any, ...]], Any]:
    """Per network (h1 activations, h2 activations, tanh(z/2)), and tau_max."""
    import casadi as ca

    nets, tau_max = _unpack(w, h1, h2)
    out = []
    for w1, b1, w2, b2, w3, b3 in nets:
        a1 = _tanh(ca.mtimes(w1, x) + b1)
        a2 = _tanh(ca.mtimes(w2, a1) + b2)
        t = ca.tanh(0.5 * (ca.dot(w3, a2) + b3))
        out.append((a1, a2, t))
    return out, tau_max


@functools.lru_cache(maxsize=4)
def linearization_function(h1: int, h2: int) -> Any:
    """casadi Function ``torque_linearization(q) -> out``: q = (weights, x (10)), out = (tau (6),
    Jacobian dtau/dx (6×10, row-major)), mN·m. The chain rule in reverse, as the numpy model."""
    import casadi as ca

    nw = weight_count(h1, h2)
    q = ca.SX.sym("q", nw + NX)
    w, x = q[:nw], q[nw:]
    nets, _ = _unpack(w, h1, h2)
    layers, tau_max = _forward(w, x, h1, h2)
    taus, rows = [], []
    for (w1, _, w2, _, w3, _), (a1, a2, t) in zip(nets, layers):
        dz = 0.5 * tau_max - 0.5 * tau_max * (t * t)  # d/dz tau_max tanh(z/2)
        g2 = (dz * w3) * (1.0 - a2 * a2)
        g1 = ca.mtimes(w2.T, g2) * (1.0 - a1 * a1)
        taus.append(tau_max * t)
        rows.append(ca.mtimes(w1.T, g1))
    out = ca.vertcat(*taus, *rows)
    return ca.Function("torque_linearization", [q], [ca.densify(out)], ["q"], ["out"])


@functools.lru_cache(maxsize=8)
def plan_torque_function(n: int, h1: int, h2: int) -> Any:
    """casadi Function ``torque_plan_<n>(q) -> tau``: q = (weights, theta (n×5, row-major),
    theta_dot (n×5, row-major)), tau (n×6, row-major), mN·m. One point's network code run in a
    loop (casadi map): the library stays small whatever n."""
    import casadi as ca

    nw = weight_count(h1, h2)
    w, x = ca.SX.sym("w", nw), ca.SX.sym("x", NX)
    layers, tau_max = _forward(w, x, h1, h2)
    point = ca.Function("torque_point", [w, x], [ca.vertcat(*(tau_max * t for _, _, t in layers))])
    q = ca.MX.sym("q", nw + 2 * NMOT * n)
    theta = ca.reshape(q[nw:nw + NMOT * n], NMOT, n)  # column k: point k
    theta_dot = ca.reshape(q[nw + NMOT * n:], NMOT, n)
    taus = point.map("torque_points", "serial", n, [0], [], {})(q[:nw], ca.vertcat(theta, theta_dot))  # (6, n)
    return ca.Function(f"torque_plan_{n}", [q], [ca.vec(taus)], ["q"], ["tau"])


#: The hand-written C sources (package data): per function a body, compiled after its defines and
#: the shared header (:func:`c_source`).
C_SOURCES_DIR = Path(__file__).with_name("c_sources")


def c_source(body: str, name: str, **defines: int) -> str:
    """The C source of ``body`` (a file in C_SOURCES_DIR) for the casadi function ``name``: the
    ``defines`` (upper-cased) and FN = name, the shared torque_common.h, then the body. Its text
    is what keys the compiled library (:mod:`fmu_controller.compiled_function`)."""
    head = "".join(f"#define {key.upper()} {int(value)}\n" for key, value in defines.items())
    return (f"{head}#define FN {name}\n" + (C_SOURCES_DIR / "torque_common.h").read_text()
            + (C_SOURCES_DIR / body).read_text())


def linearization_compiled(h1: int, h2: int) -> CompiledVectorFunction:
    """:func:`linearization_function` run as its hand-written C (interpreted without a compiler)."""
    fn = linearization_function(h1, h2)
    source = c_source("torque_linearization.c", fn.name(), h1=h1, h2=h2, nx=NX, nnet=N_OUTPUTS)
    return CompiledVectorFunction(fn, source=source, flags=PLAN_FLAGS, label="the torque networks' linearization")


def plan_torque_compiled(n: int, h1: int, h2: int) -> CompiledVectorFunction:
    """:func:`plan_torque_function` run as its hand-written C (interpreted without a compiler)."""
    fn = plan_torque_function(n, h1, h2)
    source = c_source("torque_plan.c", fn.name(), h1=h1, h2=h2, nx=NX, nnet=N_OUTPUTS, np=n, nm=NMOT)
    return CompiledVectorFunction(fn, source=source, flags=PLAN_FLAGS, label=f"the torque networks at {n} plan points")


class CompiledTorqueNetworks:
    """A TorqueModel's linearization at one state and evaluation at a plan's n points, compiled.

    ``compiled`` false (no compiler, or ``TENDON_MPC_NO_COMPILE=1``): the caller should use the
    numpy model instead, which is faster than the interpreted casadi functions; the methods
    still work, interpreted (same numbers). Outputs are views of reused buffers: valid until the
    next call of the same method.
    """

    def __init__(self, model: TorqueModel, n: int) -> None:
        h1, h2 = model.hidden
        self.n = n
        weights = weight_vector(model)
        self.nw = weights.size
        self._lin = linearization_compiled(h1, h2)
        self._plan = plan_torque_compiled(n, h1, h2)
        self._lin.input[:self.nw] = weights
        self._plan.input[:self.nw] = weights
        self.compiled = self._lin.compiled and self._plan.compiled
        out = self._lin.output
        self._tau0 = out[:N_OUTPUTS]
        jac = out[N_OUTPUTS:].reshape(N_OUTPUTS, NX)
        self._mp, self._mv = jac[:, :NMOT], jac[:, NMOT:]
        self._x = self._lin.input[self.nw:]
        self._plan_theta = self._plan.input[self.nw:self.nw + NMOT * n]
        self._plan_v = self._plan.input[self.nw + NMOT * n:]
        self._plan_tau = self._plan.output.reshape(n, N_OUTPUTS)

    @property
    def functions(self) -> list[CompiledVectorFunction]:
        return [self._lin, self._plan]

    def linearize(self, theta: np.ndarray, theta_dot: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """tau (6,), M_p (6, 5), M_v (6, 5) at one state, as ``TorqueModel.linearize``."""
        self._x[:NMOT] = theta
        self._x[NMOT:] = theta_dot
        self._lin.call_in_place()
        return self._tau0, self._mp, self._mv

    def evaluate_plan(self, theta: np.ndarray, theta_dot: np.ndarray) -> np.ndarray:
        """(n, 6) torques at the n states theta, theta_dot (n, 5), as ``TorqueModel.evaluate``."""
        self._plan_theta[:] = theta.ravel()
        self._plan_v[:] = theta_dot.ravel()
        self._plan.call_in_place()
        return self._plan_tau
