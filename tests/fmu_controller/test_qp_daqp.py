"""The direct DAQP path: its dense QP is the casadi QP, its answers are qpOASES's, its failures
are statuses; the compiled functions equal the interpreted ones and fall back without a compiler;
the compiled answer check agrees with a numpy reference."""

from __future__ import annotations

import numpy as np
import pytest

from fmu_controller import compiled_function
from fmu_controller.answer_check import answer_check_function
from fmu_controller.compiled_function import CompiledVectorFunction
from fmu_controller.mpc import MpcController, posture_table
from fmu_controller.mpc_config import MpcConfig
from fmu_controller.mpc_problem import NM, SIGMA_SCALE
from fmu_controller.mpc_result import MpcStatus
from fmu_controller.mpc_solver import QpSolution
from fmu_controller.qp_daqp import DaqpQp
from fmu_controller.qp_dense import from_full_data, to_full_data
from fmu_controller.solve_path import full_qp_data, qp_data_function
from fmu_controller.torque_model import TorqueModel

MODEL = TorqueModel.random(0)
DENSE_FIELDS = ("h", "g", "lb", "ub", "a_hard", "lb_hard", "ub_hard", "a_soft", "lo_soft", "hi_soft", "w_soft")
LOOSE = dict(theta_dot_max_rad_s=100.0, theta_ddot_max_rad_s2=100.0, tau_max_mnm=4.3, w_t=1e-2, posture_weight=1e2)


def start_state() -> tuple[np.ndarray, np.ndarray]:
    cfg = MpcConfig()
    return posture_table(cfg.path)[0].copy(), np.zeros(NM)


class Recorder:
    """Wraps a backend and keeps every (data, answer, lam_x0, lam_a0)."""

    def __init__(self, inner) -> None:
        self.inner, self.seen = inner, []

    def solve(self, data, x0, lam_x0, lam_a0):
        sol = self.inner.solve(data, x0, lam_x0, lam_a0)
        self.seen.append((data, sol, lam_x0.copy(), lam_a0.copy()))
        return sol


def recorded_qpoases_qps(rng: np.random.Generator, steps: int, **config) -> list:
    """QPs of a qpOASES controller driven from randomly perturbed states, with its answers."""
    ctl = MpcController(MpcConfig(**dict(LOOSE, backend="qpoases", **config)), MODEL)
    ctl.backend = rec = Recorder(ctl.backend)
    theta, v = start_state()
    for _ in range(steps):
        r = ctl.step(theta + rng.normal(0.0, 0.1, NM), v + rng.normal(0.0, 0.5, NM))
        theta, v = r.command.theta_rad, r.command.theta_dot_rad_s
    return rec.seen


@pytest.mark.parametrize("config", [
    dict(),                                                   # no active rows or slacks
    dict(tau_max_mnm=0.3),                                    # torque rows beyond their bounds
    dict(tau_max_mnm=0.3, w_sigma=[1e6, 1e3, 1e2, 1e5, 1e6, 1e4]),  # per-motor slack weights
    dict(theta_dot_max_rad_s=2.0),                            # velocity and braking rows active
    dict(theta_max_rad=[3.0] * NM),                           # position rows near
])
def test_daqp_answers_equal_qpoases_on_random_qps(config):
    rng = np.random.default_rng(5)
    qps = recorded_qpoases_qps(rng, 12, **config)
    backend = DaqpQp(10)
    slacks = 0.0
    for data, ref, lam_x0, lam_a0 in qps:
        assert ref.success
        for warm in ((lam_x0, lam_a0), (np.zeros_like(lam_x0), np.zeros_like(lam_a0))):  # warm and cold
            sol = backend.solve(data, ref.x, *warm)
            assert sol.success, sol.return_status
            scale = 1.0 + np.max(np.abs(ref.x))
            assert np.max(np.abs(sol.x - ref.x)) <= 1e-7 * scale
            # Same active bounds and rows, same signs (casadi's convention: > 0 at an upper bound).
            big = 1e-6 * (1.0 + np.max(np.abs(ref.lam_a)))
            assert np.array_equal(np.sign(sol.lam_a) * (np.abs(sol.lam_a) > big),
                                  np.sign(ref.lam_a) * (np.abs(ref.lam_a) > big))
        slacks = max(slacks, float(np.max(ref.x[60:])))
    if "tau_max_mnm" in config:
        assert slacks * SIGMA_SCALE > 1e-3  # the case really exercises the slacks


@pytest.mark.parametrize("n", [5, 10, 13])
def test_dense_assembly_is_the_casadi_qp(n):
    rng = np.random.default_rng(2)
    ctl = MpcController(MpcConfig(**LOOSE, horizon=n), MODEL)
    qp_data = qp_data_function(n, 0.01)
    theta, v = start_state()
    for _ in range(5):
        th, vv = theta + rng.normal(0.0, 0.3, NM), rng.normal(0.0, 2.0, NM)
        lin = tuple(np.asarray(x) for x in MODEL.linearize(th, vv))
        z = np.concatenate([rng.normal(0.0, 2.0, 5 * n), rng.uniform(0.0, 1.0, n), np.zeros(6 * n)])
        p = ctl._parameters(th, vv, z, lin)
        path = ctl.solve_path
        dense = path.assembler.assemble(path.parts(p))
        full = from_full_data(full_qp_data(qp_data, p), n)
        for name in DENSE_FIELDS:
            got, want = getattr(dense, name), getattr(full, name)
            assert np.array_equal(np.isinf(got), np.isinf(want)), name
            fin = np.isfinite(want)
            assert np.allclose(got[fin], want[fin], rtol=1e-12, atol=1e-12 * (1.0 + np.max(np.abs(want[fin])))), name
        # The full QP put back together from the dense one is the casadi QP's, slacks included.
        back = to_full_data(dense)
        for name, want in full_qp_data(qp_data, p).items():
            want = want.full() if name in ("h", "a") else want.full().ravel()  # casadi's vectors are columns
            assert back[name].shape == want.shape and np.array_equal(np.isinf(back[name]), np.isinf(want)), name
            fin = np.isfinite(want)
            assert np.allclose(back[name][fin], want[fin], rtol=1e-12,
                               atol=1e-12 * (1.0 + np.max(np.abs(want[fin])))), name
        assert all(np.array_equal(getattr(from_full_data(back, n), f), getattr(dense, f)) for f in DENSE_FIELDS)


def test_screened_rows_hold_everywhere_in_the_box():
    rng = np.random.default_rng(4)
    data, _, _, _ = recorded_qpoases_qps(rng, 3, theta_dot_max_rad_s=2.0)[-1]
    qp = from_full_data(data, 10)
    backend = DaqpQp(10)
    kept = backend._kept_hard_rows(qp)
    dropped = np.setdiff1d(np.arange(qp.a_hard.shape[0]), kept)
    assert 0 < kept.size < qp.a_hard.shape[0]
    corners = rng.integers(0, 2, (2000, qp.m)).astype(bool)
    ys = np.where(corners, qp.ub, qp.lb)  # the row extremes over the box sit at its corners
    rows = ys @ qp.a_hard[dropped].T
    assert np.all(rows >= qp.lb_hard[dropped]) and np.all(rows <= qp.ub_hard[dropped])


def test_daqp_failures_are_statuses_not_exceptions():
    rng = np.random.default_rng(6)
    data, ref, lam_x0, lam_a0 = recorded_qpoases_qps(rng, 2, tau_max_mnm=0.3)[-1]
    g = np.array(data["g"]).ravel()
    g[:60] = np.nan
    sol = DaqpQp(10).solve(dict(data, g=g), ref.x, lam_x0, lam_a0)
    assert not sol.success and "non-finite" in sol.return_status and np.all(np.isnan(sol.x))
    # One guess of the violated torque rows from a cold start cannot be right here.
    sol = DaqpQp(10, soft_iterations=1).solve(data, ref.x, np.zeros_like(lam_x0), np.zeros_like(lam_a0))
    assert not sol.success and "guesses" in sol.return_status
    sol = DaqpQp(10).solve(dict(data, h=np.eye(3)), ref.x, lam_x0, lam_a0)
    assert not sol.success and "expected h" in sol.return_status
    sol = DaqpQp(10).solve(dict(data, h=-np.array(data["h"].full())), ref.x, lam_x0, lam_a0)
    assert not sol.success  # a negative definite "Hessian": DAQP's factorisation fails (or the check above)


class FailingDaqp:
    """Stands in for the daqp module: every solve stops at the iteration limit."""

    @staticmethod
    def solve(h, f, a, bu, bl, sense, **settings):
        return np.full(h.shape[0], np.nan), np.nan, -4, {"iterations": settings.get("iter_limit", 0), "lam": None}


def test_controller_hands_a_failed_dense_qp_to_qpoases():
    ctl = MpcController(MpcConfig(**LOOSE), MODEL)
    ctl.backend._daqp = FailingDaqp
    r = ctl.step(*start_state())
    assert ctl.backend.stats["failures"] == 1
    assert r.solver_success and "exit flag -4" in r.solver_return and "qpOASES" in r.solver_return
    assert r.status == MpcStatus.OK


def test_zero_weights_can_make_h_singular_so_qpoases_solves_them():
    from fmu_controller.mpc_solver import CasadiQp

    ctl = MpcController(MpcConfig(**dict(LOOSE, w_a=0.0)), MODEL)
    assert isinstance(ctl.backend, CasadiQp) and ctl.backend.name == "qpoases"
    assert ctl.step(*start_state()).status == MpcStatus.OK
    assert isinstance(MpcController(MpcConfig(**LOOSE), MODEL).backend, DaqpQp)


def test_compiled_function_equals_interpreted_and_is_cached(tmp_path, monkeypatch):
    fn = answer_check_function(10, 0.01)
    q = np.random.default_rng(0).normal(0.0, 1.0, fn.size1_in(0))
    compiled = CompiledVectorFunction(fn, cache_dir=tmp_path)
    assert compiled.compiled, compiled.reason
    want = np.asarray(fn(q)).ravel()
    assert np.allclose(compiled(q), want, rtol=1e-14, atol=1e-14)
    libs = sorted(tmp_path.glob("*.so"))
    assert len(libs) == 1
    mtime = libs[0].stat().st_mtime_ns
    again = CompiledVectorFunction(fn, cache_dir=tmp_path)  # the cached library, not a new compile
    assert again.compiled and libs[0].stat().st_mtime_ns == mtime and len(list(tmp_path.glob("*.so"))) == 1
    monkeypatch.setenv("CC", "/nonexistent/cc")
    monkeypatch.setenv("PATH", str(tmp_path))  # no gcc either
    missing = CompiledVectorFunction(fn, cache_dir=tmp_path / "other")
    assert not missing.compiled and "no C compiler" in missing.reason
    assert np.allclose(missing(q), want, rtol=1e-14, atol=1e-14)
    monkeypatch.setenv(compiled_function.NO_COMPILE_ENV, "1")
    assert not CompiledVectorFunction(fn, cache_dir=tmp_path).compiled


def test_one_function_with_other_flags_gets_its_own_library(tmp_path):
    import casadi as ca

    x = ca.MX.sym("x", 3)
    fn = ca.Function("flags_probe", [x], [ca.sin(x) * 2.0])
    default = CompiledVectorFunction(fn, cache_dir=tmp_path)
    unoptimised = CompiledVectorFunction(fn, cache_dir=tmp_path, flags=("-O0", "-fPIC", "-shared"))
    assert default.compiled and unoptimised.compiled
    assert default.library != unoptimised.library and len(list(tmp_path.glob("*.so"))) == 2
    q = np.array([0.1, -2.0, 3.0])
    np.testing.assert_allclose(unoptimised(q).copy(), default(q), rtol=1e-15)


def test_compiled_function_rejects_other_signatures():
    import casadi as ca

    x, y = ca.SX.sym("x", 2), ca.SX.sym("y", 2)
    with pytest.raises(ValueError, match="expected one input and one output"):
        CompiledVectorFunction(ca.Function("f", [x, y], [x]))
    with pytest.raises(ValueError, match="expected a dense column output"):
        CompiledVectorFunction(ca.Function("g", [x], [ca.mtimes(x, x.T)]))


def _numpy_check(ctl: MpcController, x: np.ndarray, theta0, v0, lin) -> bool:
    """The answer check written out in numpy (the controller's definition before compilation)."""
    from fmu_controller import safety

    cfg, b, n = ctl.config, ctl.bounds, ctl.n
    a, s, sigma = ctl._split(x)
    tol = cfg.feasibility_tol
    if np.any(a < b.theta_ddot_min - tol) or np.any(a > b.theta_ddot_max + tol):
        return False
    if np.any(s < -tol) or np.any(s > 1.0 + tol) or np.any(sigma < -tol):
        return False
    theta = theta0 + cfg.dt_s * np.arange(1, n + 1)[:, None] * v0 + ctl._c_theta @ a
    v = v0 + ctl._c_v @ a
    if safety.violation(b, theta, v) > tol:
        return False
    tau0, mp, mv = lin
    tau = tau0 + (theta - theta0) @ mp.T + (v - v0) @ mv.T
    return bool(np.all(tau - sigma <= np.array(cfg.tau_max_mnm) + tol)
                and np.all(tau + sigma >= np.array(cfg.tau_min_mnm) - tol))


def test_compiled_answer_check_agrees_with_numpy_on_random_answers():
    rng = np.random.default_rng(8)
    ctl = MpcController(MpcConfig(**dict(LOOSE, tau_max_mnm=0.5, theta_dot_max_rad_s=3.0)), MODEL)
    theta, v = start_state()
    r = ctl.step(theta, v)
    good = np.concatenate([r.plan.theta_ddot_rad_s2.ravel(), r.plan.s, r.plan.sigma_mnm.ravel() / SIGMA_SCALE])
    lin = tuple(np.asarray(x) for x in MODEL.linearize(theta, v))
    verdicts = []
    for k in range(300):
        x = good + rng.normal(0.0, [1e-9, 1e-3, 0.3, 3.0][k % 4], good.shape)
        sol = QpSolution(x=x, lam_x=np.zeros(120), lam_a=np.zeros(320), success=True, return_status="", iterations=1)
        plan = ctl._checked_plan(sol, theta, v, lin)
        assert (plan is not None) == _numpy_check(ctl, x, theta, v, lin)
        verdicts.append(plan is not None)
        if plan is not None:
            assert np.allclose(plan.theta, theta + 0.01 * np.arange(1, 11)[:, None] * v + ctl._c_theta @ plan.a)
    assert 0 < sum(verdicts) < len(verdicts)  # both verdicts occur
    for garbage in (np.full(120, np.nan), np.where(np.arange(120) == 7, np.inf, good), np.zeros(7)):
        sol = QpSolution(x=garbage, lam_x=np.zeros(120), lam_a=np.zeros(320), success=True, return_status="",
                         iterations=1)
        assert ctl._checked_plan(sol, theta, v, lin) is None


def test_interpreted_step_functions_give_the_same_steps(monkeypatch):
    compiled = MpcController(MpcConfig(**dict(LOOSE, tau_max_mnm=0.5)), MODEL)
    monkeypatch.setenv(compiled_function.NO_COMPILE_ENV, "1")
    interpreted = MpcController(MpcConfig(**dict(LOOSE, tau_max_mnm=0.5)), MODEL)
    assert compiled.solve_path.parts.compiled and not interpreted.solve_path.parts.compiled and not interpreted._check.compiled
    theta, v = start_state()
    for _ in range(5):
        a, b = compiled.step(theta, v), interpreted.step(theta, v)
        assert a.status == b.status == MpcStatus.OK
        assert np.allclose(a.plan.theta_ddot_rad_s2, b.plan.theta_ddot_rad_s2, rtol=1e-9, atol=1e-9)
        assert np.allclose(a.plan.sigma_mnm, b.plan.sigma_mnm, rtol=1e-9, atol=1e-9)
        theta, v = a.command.theta_rad, a.command.theta_dot_rad_s


def test_the_solve_path_is_chosen_once_from_the_config():
    from fmu_controller.mpc_solver import CasadiQp
    from fmu_controller.solve_path import DenseDaqpPath, FullQpPath, NlpPath

    assert isinstance(MpcController(MpcConfig(**LOOSE), MODEL).solve_path, DenseDaqpPath)
    path = MpcController(MpcConfig(**dict(LOOSE, backend="qpoases")), MODEL).solve_path
    assert isinstance(path, FullQpPath) and isinstance(path.backend, CasadiQp)
    nlp = MpcController(MpcConfig(**dict(LOOSE, solver_mode="nlp")), MODEL)
    assert isinstance(nlp.solve_path, NlpPath) and nlp.backend is None
