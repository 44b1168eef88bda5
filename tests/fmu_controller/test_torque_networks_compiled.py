"""The compiled torque networks equal the numpy model, for any weights of an architecture, and the
controller falls back to the numpy model without a compiler."""

from __future__ import annotations

import numpy as np
import pytest

from fmu_controller import compiled_function
from fmu_controller.mpc import MpcController
from fmu_controller.mpc_config import MpcConfig
from fmu_controller.torque_model import TorqueModel, default_model_path
from fmu_controller.torque_networks_compiled import CompiledTorqueNetworks
from plant_models import params as P

N = 10


def _states(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Positions over twice the bounds and velocities up to ±60 rad/s: saturated units included."""
    return rng.uniform(-2, 2, (n, 5)) * np.asarray(P.THETA_MAX_RAD), rng.uniform(-60, 60, (n, 5))


MODELS = {"shipped": lambda: TorqueModel.load(default_model_path()), "random": lambda: TorqueModel.random(3),
          "other architecture": lambda: TorqueModel.random(4, hidden=(4, 7))}


@pytest.mark.parametrize("name", list(MODELS))
def test_compiled_networks_equal_the_numpy_model(name):
    model = MODELS[name]()
    nets = CompiledTorqueNetworks(model, N)
    assert nets.compiled, [f.reason for f in nets.functions]
    rng = np.random.default_rng(11)
    for _ in range(20):
        theta, v = _states(rng, N)
        tau, mp, mv = model.linearize(theta[0], v[0])
        got = nets.linearize(theta[0], v[0])
        for want, have in zip((tau, mp, mv), got):
            assert have.shape == want.shape
            np.testing.assert_allclose(have, want, rtol=0.0, atol=1e-12)
        np.testing.assert_allclose(nets.evaluate_plan(theta, v), model.evaluate(theta, v), rtol=0.0, atol=1e-12)


def test_one_library_serves_every_model_of_an_architecture():
    a, b = CompiledTorqueNetworks(TorqueModel.random(1), N), CompiledTorqueNetworks(TorqueModel.random(2), N)
    assert [f.library for f in a.functions] == [f.library for f in b.functions]
    theta, v = _states(np.random.default_rng(0), N)
    assert not np.allclose(a.evaluate_plan(theta, v), b.evaluate_plan(theta, v))  # each its own weights


def test_non_finite_states_give_non_finite_torques():
    nets = CompiledTorqueNetworks(TorqueModel.random(5), N)
    theta, v = _states(np.random.default_rng(1), N)
    theta[3, 2] = np.nan
    tau = nets.evaluate_plan(theta, v)
    assert np.isnan(tau[3]).all() and np.isfinite(np.delete(tau, 3, axis=0)).all()
    tau0, mp, _ = nets.linearize(theta[3], v[3])
    assert np.isnan(tau0).all() and np.isnan(mp).all()


def test_extreme_states_equal_the_numpy_model():
    """act's own exp (c_sources/torque_common.h) at the ends of its range: units driven to ±1 by
    huge or infinite sums (the clamp at -40), and tiny ones, against numpy's exp."""
    model = TorqueModel.random(7)
    nets = CompiledTorqueNetworks(model, N)
    theta, v = _states(np.random.default_rng(3), N)
    theta[1], v[2], theta[3, 0] = 1e300, -1e300, np.inf
    v[4, 1], theta[5], v[5] = -np.inf, 1e-300, -1e-300
    theta[6] *= 1e-9
    with np.errstate(all="ignore"):
        want = model.evaluate(theta, v)
    got = nets.evaluate_plan(theta, v)
    assert np.array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got[~np.isnan(want)], want[~np.isnan(want)], rtol=0.0, atol=1e-12)


def test_the_avx2_copy_gives_the_bits_of_the_plain_one(tmp_path):
    """The networks' C runs an AVX2 copy where the machine has it (torque_common.h); built
    without it (TORQUE_NO_AVX2) the plain copy must give the same bits."""
    from fmu_controller.compiled_function import CompiledVectorFunction
    from fmu_controller.torque_model import N_OUTPUTS
    from fmu_controller.torque_networks_compiled import (PLAN_FLAGS, NMOT, NX, c_source, linearization_function,
                                                         plan_torque_function)

    model = TorqueModel.random(8)
    nets = CompiledTorqueNetworks(model, N)  # functions: the linearization, then the plan
    h1, h2 = model.hidden
    fns = (linearization_function(h1, h2), plan_torque_function(N, h1, h2))
    plain = [CompiledVectorFunction(fn, cache_dir=tmp_path, flags=(*PLAN_FLAGS, "-DTORQUE_NO_AVX2"),
                                    source=c_source(body, fn.name(), h1=h1, h2=h2, nx=NX, nnet=N_OUTPUTS, **extra))
             for fn, body, extra in zip(fns, ("torque_linearization.c", "torque_plan.c"), ({}, {"np": N, "nm": NMOT}))]
    assert all(f.compiled for f in plain) and all(f.compiled for f in nets.functions)
    rng = np.random.default_rng(4)
    for _ in range(5):
        for have, want in zip(nets.functions, plain):
            q = rng.standard_normal(have.n_in) * 3.0
            assert np.array_equal(have(q), want(q))


def test_interpreted_networks_and_the_controller_fallback(monkeypatch):
    model = TorqueModel.random(6)
    compiled = CompiledTorqueNetworks(model, N)
    monkeypatch.setenv(compiled_function.NO_COMPILE_ENV, "1")
    interpreted = CompiledTorqueNetworks(model, N)
    assert not interpreted.compiled
    theta, v = _states(np.random.default_rng(2), N)
    np.testing.assert_allclose(interpreted.evaluate_plan(theta, v), compiled.evaluate_plan(theta, v), atol=1e-13)
    for want, have in zip([x.copy() for x in compiled.linearize(theta[0], v[0])],
                          interpreted.linearize(theta[0], v[0])):
        np.testing.assert_allclose(have, want, rtol=0.0, atol=1e-13)
    # Without a compiler the controller evaluates the numpy model (faster than interpreted casadi).
    assert MpcController(MpcConfig(), model)._networks is None
