"""Horizons other than the paper's N = 10: their compiled step functions compute what the symbolic
ones do, a controller at either end of the documented range (N = 5, N = 40) solves inside its
bounds, a horizon compiled on first use says so before and after (naming the cache), and BLAS
runs on one thread inside the solve."""

from __future__ import annotations

import re

import numpy as np
import pytest

from fmu_controller import compiled_function
from fmu_controller.blas_threads import _thread_local_setters
from fmu_controller.mpc import MpcController, posture_table
from fmu_controller.mpc_build import BUNDLED_HORIZONS
from fmu_controller.mpc_config import MpcConfig
from fmu_controller.mpc_problem import NM, NT
from fmu_controller.mpc_result import MpcStatus
from fmu_controller.torque_model import TorqueModel
from plant_models.transmission import TendonPlant

MODEL = TorqueModel.random(0)


def _close(got: np.ndarray, want: np.ndarray, rtol: float = 1e-12) -> bool:
    """Equal infinities (the absent bounds) and finite entries within rtol of the largest one."""
    fin = np.isfinite(want)
    assert fin.sum() > want.size // 2  # the comparison is about numbers
    return bool(np.array_equal(got[~fin], want[~fin])
                and np.allclose(got[fin], want[fin], rtol=rtol, atol=rtol * (1.0 + np.max(np.abs(want[fin])))))


@pytest.mark.parametrize("n", [5, 40])
def test_a_horizons_compiled_functions_equal_the_symbolic_ones(n):
    rng = np.random.default_rng(n)
    ctl = MpcController(MpcConfig(horizon=n), MODEL)
    path = ctl.solve_path
    functions = [path.parts, ctl._check, *ctl._networks.functions]
    assert all(f.compiled for f in functions), [f.reason for f in functions]
    theta0 = posture_table(ctl.config.path)[0]
    for _ in range(3):
        th, v = theta0 + rng.normal(0.0, 0.3, NM), rng.normal(0.0, 2.0, NM)
        lin = tuple(np.asarray(x) for x in MODEL.linearize(th, v))
        z = np.concatenate([rng.normal(0.0, 2.0, NM * n), rng.uniform(0.0, 1.0, n), np.zeros(NT * n)])
        p = ctl._parameters(th, v, z, lin)
        assert _close(path.parts(p), np.asarray(path.parts.fn(p)).ravel())
        q = ctl._check.input.copy()
        q[:z.size] = z + rng.normal(0.0, 0.1, z.size)
        assert _close(ctl._check(q), np.asarray(ctl._check.fn(q)).ravel())
        theta, theta_dot = th + rng.normal(0.0, 0.2, (n, NM)), rng.normal(0.0, 2.0, (n, NM))
        assert _close(ctl._networks.evaluate_plan(theta, theta_dot), MODEL.evaluate(theta, theta_dot))


@pytest.mark.parametrize("n", [5, 40])
def test_a_controller_at_the_ends_of_the_range_solves_inside_its_bounds(n):
    config = MpcConfig(horizon=n)
    ctl = MpcController(config, MODEL)
    plant = TendonPlant(theta0=posture_table(config.path)[0])
    theta, theta_dot = plant.theta.copy(), plant.theta_dot.copy()
    lo, hi = np.array(config.theta_min_rad), np.array(config.theta_max_rad)
    for _ in range(8):
        r = ctl.step(theta, theta_dot)
        assert r.status == MpcStatus.OK and r.solver_success, r.solver_return
        assert r.plan.theta_rad.shape == (n, NM)
        assert np.all(r.plan.theta_rad >= lo - config.feasibility_tol) and np.all(r.plan.theta_rad <= hi + config.feasibility_tol)
        assert np.all(np.abs(r.plan.theta_dot_rad_s) <= np.array(config.theta_dot_max_rad_s) + config.feasibility_tol)
        assert np.all(np.abs(r.command.theta_ddot_rad_s2) <= np.array(config.theta_ddot_max_rad_s2) + 1e-9)
        out = plant.step(r.command.theta_rad, r.command.theta_dot_rad_s)
        theta, theta_dot = out.theta, out.theta_dot
    assert ctl.xi > 0.0 and ctl.backend.stats["failures"] == 0


def test_a_horizon_compiled_on_first_use_says_so_with_the_cache(tmp_path, monkeypatch, caplog):
    assert 5 not in BUNDLED_HORIZONS
    cache = tmp_path / "cold-cache"
    monkeypatch.setenv(compiled_function.CACHE_ENV, str(cache))
    monkeypatch.setattr(compiled_function, "_LIBRARIES", {})  # nothing known to this process either
    with caplog.at_level("WARNING", logger="fmu_controller"):
        ctl = MpcController(MpcConfig(horizon=5), MODEL)
    messages = [r.getMessage() for r in caplog.records if r.name == "fmu_controller.compiled_function"]
    assert ctl.solve_path.parts.compiled and ctl.solve_path.parts.library.parent == cache
    for what in ("the QP pieces of horizon N = 5", "the answer check of horizon N = 5"):
        before = [m for m in messages if m.startswith(f"compiling {what} ")]
        after = [m for m in messages if re.fullmatch(rf"compiled {what} in \d+\.\d s \(cache: {re.escape(str(cache))}\)", m)]
        assert len(before) == 1 and f"(cache: {cache})" in before[0] and len(after) == 1, messages
        assert messages.index(before[0]) < messages.index(after[0])
    caplog.clear()
    monkeypatch.setattr(compiled_function, "_LIBRARIES", {})
    with caplog.at_level("WARNING", logger="fmu_controller"):
        MpcController(MpcConfig(horizon=5), MODEL)  # now from the cache: nothing to announce
    assert not [r for r in caplog.records if "compil" in r.getMessage()]


def test_blas_runs_on_one_thread_inside_the_solve_and_as_before_after_it():
    setters = _thread_local_setters()
    if not setters:
        pytest.skip("numpy's BLAS is not an OpenBLAS with a per-thread setting")
    setter = setters[0]

    def current() -> int:
        value = setter(1)  # the call returns the setting it replaces: put it back
        setter(value)
        return value

    ctl = MpcController(MpcConfig(horizon=20), MODEL)
    seen = []
    solve_dense = ctl.solve_path.backend.solve_dense
    ctl.solve_path.backend.solve_dense = lambda *a: seen.append(current()) or solve_dense(*a)
    previous = setter(3)
    try:
        r = ctl.step(posture_table(ctl.config.path)[0],
                     np.zeros(NM))
        after = current()
    finally:
        setter(previous)
    assert r.status == MpcStatus.OK and seen == [1] and after == 3
