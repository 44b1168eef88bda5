"""The native QP (nm_qp_dense.c, nm_qp_daqp.c) against the Python solve path it follows.

The QPs are those of real controller steps: a Python MpcController runs a closed loop (its
command fed back as the measurement, with small perturbations), once with the default torque
bounds and once with bounds tight enough that torque slacks are active, and every step's
parameter vector and warm start is recorded with the Python answer. The C must assemble the
same QP (exactly where numpy is exact, to the last bits where numpy's BLAS sums in its own
order) and give DAQP's answer: x and the multipliers to ~1e-10, the same success, iterations
and status.

stubs_qp.c stands in for nm_controller.c's clock and shows the module's buffers to the test.
"""

from __future__ import annotations

import ctypes
import subprocess
from pathlib import Path

import numpy as np
import pytest

from cosim.packaging.daqp_source import DAQP_FLAGS, daqp_sources
from cosim.packaging.native_fmu import DAQP_ALLOCATOR
from fmu_controller.mpc import MpcController
from fmu_controller.mpc_config import MpcConfig
from fmu_controller.mpc_problem import NM, NT, row_count
from fmu_controller.native_sources import write_horizon_sources
from fmu_controller.qp_dense import hard_rows
from fmu_controller.supervisor import SupervisorConfig
from fmu_controller.torque_model import TorqueModel
from tests.native.c_types import ctypes_struct
from tests.native.native_lib import build_library, compiler, ptr

HERE = Path(__file__).resolve().parent
MODEL = Path(__file__).resolve().parents[2] / "fmu_controller" / "data" / "torque_ann.npz"
HORIZONS = (10, 30)
STEPS = {10: 250, 30: 100}


Solution = ctypes_struct("nm_qp_solution")


@pytest.fixture(scope="module")
def qp_objects(tmp_path_factory):
    """DAQP's objects and the generated sources, for the libraries below."""
    out = tmp_path_factory.mktemp("qp")
    daqp = daqp_sources()
    # DAQP with the flags of its own setup.py (the Python package's build), not the project's, and
    # its allocations through the QP's arena, as in the FMU.
    objects = []
    for src in daqp.c_files:
        obj = out / f"daqp_{src.stem}.o"
        done = subprocess.run([compiler(), *DAQP_FLAGS, *DAQP_ALLOCATOR, "-fPIC", *(f"-I{d}" for d in daqp.include_dirs),
                               "-c", str(src), "-o", str(obj)], capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
        objects.append(obj)
    generated = write_horizon_sources(out / "gen", horizons=HORIZONS)
    return out, list(daqp.include_dirs), [*generated, *objects]


@pytest.fixture(scope="module")
def lib(qp_objects):
    return _qp_library(qp_objects, "qp")


@pytest.fixture(scope="module")
def lib_plain(qp_objects):
    """The same without the AVX2 copy of the assembly (nm_types.h NM_NO_AVX2)."""
    return _qp_library(qp_objects, "qp_plain", flags=("-O2", "-DNM_NO_AVX2"))


def _qp_library(qp_objects, name: str, flags: tuple[str, ...] = ("-O2",)):
    out, include, extra = qp_objects
    lib = build_library(out, ["nm_qp_dense.c", "nm_qp_daqp.c", "nm_daqp_arena.c", HERE / "stubs_qp.c", *extra],
                        name=name, include=include, flags=flags)
    vp, dp = ctypes.c_void_p, ctypes.POINTER(ctypes.c_double)
    lib.nm_horizon_find.restype = vp
    lib.nm_qp_create.restype = vp
    lib.nm_qp_create.argtypes = [vp, ctypes.c_double, dp, dp, ctypes.c_int]
    lib.nm_qp_free.argtypes = [vp]
    lib.nm_qp_solve.argtypes = [vp, dp, dp, dp, ctypes.POINTER(Solution), dp, dp]
    lib.nm_qp_assemble.argtypes = [vp]
    lib.nm_qp_kept_hard_rows.argtypes = [vp]
    lib.nm_qp_test_kept.restype = ctypes.POINTER(ctypes.c_int)
    lib.nm_qp_test_kept.argtypes = [vp, ctypes.POINTER(ctypes.c_int)]
    for name in ("parts", "hess", "a_soft", "a_hard", "kron_factors", "lb", "ub", "lb_hard", "ub_hard", "lo_soft",
                 "hi_soft"):
        fn = getattr(lib, f"nm_qp_test_{name}")
        fn.restype, fn.argtypes = dp, [vp]
    return lib


def _record(config: MpcConfig, steps: int, seed: int) -> tuple[MpcController, list[dict]]:
    """A closed loop of the Python controller; each step's (p, warm start) and its answer."""
    # The supervisor off: a loop started at rest away from the path must keep solving.
    ctl = MpcController(config, TorqueModel.load(MODEL), supervisor=SupervisorConfig(enabled=False))
    path = ctl.solve_path
    records: list[dict] = []
    solve = path.solve

    def recording(p, warm):
        sol, times = solve(p, warm)
        records.append({"p": p.copy(), "z": warm[0].copy(), "lam_x": warm[1].copy(), "lam_a": warm[2].copy(), "x": sol.x.copy(),
                        "lam_x_out": sol.lam_x.copy(), "lam_a_out": sol.lam_a.copy(), "success": sol.success,
                        "iterations": sol.iterations, "status": sol.return_status,
                        "py_s": times})
        return sol, times

    path.solve = recording
    rng = np.random.default_rng(seed)
    theta, v = np.zeros(NM), np.zeros(NM)
    for k in range(steps):
        res = ctl.step(theta, v)
        theta = np.array(res.command.theta_rad, dtype=float) + 1e-4 * rng.standard_normal(NM)
        v = np.array(res.command.theta_dot_rad_s, dtype=float) + 1e-3 * rng.standard_normal(NM)
        if k % 50 == 25:  # a knock: the plan must be rebuilt from a state it did not expect
            v = v + 0.05 * rng.standard_normal(NM)
    return ctl, records


@pytest.fixture(scope="module", params=[("default", 10), ("tight_torque", 10), ("tight_torque", 30)],
                ids=lambda p: f"{p[0]}-N{p[1]}")
def loop(request):
    name, n = request.param
    if name == "default":
        config = MpcConfig(horizon=n)
    else:
        config = MpcConfig(horizon=n, tau_max_mnm=0.3, tau_min_mnm=-0.3)
    ctl, records = _record(config, STEPS[n], seed=1 if name == "default" else 2)
    return name, config, ctl, records


def _native_qp(lib, config: MpcConfig):
    c_up, c_low = (np.array(g, dtype=float) for g in config.braking_gains_s())
    h = lib.nm_horizon_find(config.horizon)
    assert h
    qp = lib.nm_qp_create(h, config.dt_s, ptr(c_up), ptr(c_low), config.qp_max_iter)
    assert qp
    return qp, (c_up, c_low)


def _array(pointer, count: int) -> np.ndarray:
    return np.ctypeslib.as_array(pointer, shape=(count,)).copy()


def test_constant_rows_equal_python(lib, loop):
    _, config, ctl, _ = loop
    N = config.horizon
    qp, (c_up, c_low) = _native_qp(lib, config)
    try:
        m = 6 * N
        assert np.array_equal(_array(lib.nm_qp_test_a_hard(qp), 4 * NM * N * m), hard_rows(N, config.dt_s, c_up, c_low).ravel())
        kf = _array(lib.nm_qp_test_kron_factors(qp), N * N * 5)
        py = ctl.solve_path.assembler._kron_factors.ravel()
        # C'C summed in index order here, by BLAS in numpy: equal to rounding.
        rel = np.max(np.abs(kf - py) / np.maximum(np.abs(py), 1e-300))
        print(f"Kronecker factors: largest relative difference to numpy {rel:.2e}")
        assert rel <= 1e-15
    finally:
        lib.nm_qp_free(qp)


def test_assembly_equals_python(lib, loop):
    """D exactly, H (R'R formed by stages in C, by BLAS in numpy) to 1e-14 of max |H| (largest
    difference printed)."""
    _, config, ctl, records = loop
    path = ctl.solve_path
    N = config.horizon
    qp, _ = _native_qp(lib, config)
    worst = 0.0
    try:
        for rec in records[::5]:
            parts = np.array(path.parts(rec["p"]), dtype=float)
            dense = path.assembler.assemble(parts)
            c_parts = np.ctypeslib.as_array(lib.nm_qp_test_parts(qp), shape=(parts.size,))
            c_parts[:] = parts
            lib.nm_qp_assemble(qp)
            m = dense.m
            assert np.array_equal(_array(lib.nm_qp_test_a_soft(qp), NT * N * m), dense.a_soft.ravel())
            hess = _array(lib.nm_qp_test_hess(qp), m * m).reshape(m, m)
            scale = np.abs(dense.h).max()
            diff = np.abs(hess - dense.h).max() / scale
            worst = max(worst, diff)
            assert diff < 1e-14
    finally:
        lib.nm_qp_free(qp)
    print(f"H: largest difference to numpy {worst:.2e} of max |H|")


def test_the_avx2_assembly_gives_the_bits_of_the_plain_one(lib, lib_plain, loop):
    _, config, ctl, records = loop
    path = ctl.solve_path
    qps = [_native_qp(lib, config)[0], _native_qp(lib_plain, config)[0]]
    m, N = path.assembler.m, config.horizon
    try:
        for rec in records[::9]:
            parts = np.array(path.parts(rec["p"]), dtype=float)
            out = []
            for library, qp in zip((lib, lib_plain), qps):
                np.ctypeslib.as_array(library.nm_qp_test_parts(qp), shape=(parts.size,))[:] = parts
                library.nm_qp_assemble(qp)
                out.append((_array(library.nm_qp_test_hess(qp), m * m), _array(library.nm_qp_test_a_soft(qp), NT * N * m)))
            assert all(np.array_equal(a, b) for a, b in zip(*out))
    finally:
        lib.nm_qp_free(qps[0])
        lib_plain.nm_qp_free(qps[1])


def _kept(lib, qp) -> np.ndarray:
    count = ctypes.c_int()
    rows = lib.nm_qp_test_kept(qp, ctypes.byref(count))
    return np.array([rows[i] for i in range(count.value)], dtype=np.int64)


def test_screening_equals_python(lib, loop):
    """The kept hard rows, also with bounds moved onto a row's range over the box (where the
    relative margin decides) and with a changed box (the ranges are remade)."""
    _, config, ctl, records = loop
    path = ctl.solve_path
    backend = path.backend
    qp, _ = _native_qp(lib, config)
    rng = np.random.default_rng(3)
    try:
        for i, rec in enumerate(records[::7]):
            parts = np.array(path.parts(rec["p"]), dtype=float)
            dense = path.assembler.assemble(parts)
            np.ctypeslib.as_array(lib.nm_qp_test_parts(qp), shape=(parts.size,))[:] = parts
            lib.nm_qp_assemble(qp)
            # Views of the C's bounds (writable); laid out as numpy does, to the bit.
            c_bounds = {name: np.ctypeslib.as_array(getattr(lib, f"nm_qp_test_{name}")(qp),
                                                    shape=(getattr(dense, name).size,))
                        for name in ("lb", "ub", "lb_hard", "ub_hard", "lo_soft", "hi_soft")}
            for name, c_value in c_bounds.items():
                assert np.array_equal(c_value, getattr(dense, name)), name
                assert np.array_equal(np.signbit(c_value), np.signbit(getattr(dense, name))), name
            pos, neg = np.maximum(dense.a_hard, 0.0), np.minimum(dense.a_hard, 0.0)
            lo, hi = pos @ dense.lb + neg @ dense.ub, pos @ dense.ub + neg @ dense.lb
            rows = rng.choice(lo.size, size=20, replace=False)
            margin = 1e-9 * (np.abs(dense.a_hard) @ np.maximum(np.abs(dense.lb), np.abs(dense.ub)) + 1.0)
            shift = rng.choice([-2.0, -1.1, -0.9, 0.9, 1.1, 2.0], size=20) * margin[rows]
            # Both sides' bounds moved alike: rows onto the edge of their range, and a tighter box.
            for bounds in (c_bounds, {name: getattr(dense, name) for name in c_bounds}):
                bounds["ub_hard"][rows[:10]] = hi[rows[:10]] + shift[:10]
                bounds["lb_hard"][rows[10:]] = lo[rows[10:]] + shift[10:]
                if i % 3 == 2:
                    bounds["ub"][: 5] *= 0.5
            lib.nm_qp_kept_hard_rows(qp)
            assert np.array_equal(_kept(lib, qp), backend._kept_hard_rows(dense))
    finally:
        lib.nm_qp_free(qp)


def test_solve_equals_python_dense_daqp_path(lib, loop):
    name, config, ctl, records = loop
    N = config.horizon
    qp, _ = _native_qp(lib, config)
    nz, rows = 12 * N, row_count(N)
    sol = Solution()
    data_s, solve_s = ctypes.c_double(), ctypes.c_double()
    worst = {"x": 0.0, "lam_x": 0.0, "lam_a": 0.0}
    active_slacks = 0
    times = []
    try:
        for rec in records:
            lib.nm_qp_solve(qp, ptr(rec["p"]), ptr(rec["lam_x"]), ptr(rec["lam_a"]), ctypes.byref(sol),
                            ctypes.byref(data_s), ctypes.byref(solve_s))
            status = sol.status.decode()
            assert bool(sol.success) == rec["success"], (status, rec["status"])
            if not rec["success"]:
                assert status.startswith(rec["status"].split("; qpOASES")[0])
                assert status.endswith("; no qpOASES in the native controller")
                continue
            assert status == rec["status"]
            assert sol.iterations == rec["iterations"]
            for key, ptr_, size, ref in (("x", sol.x, nz, "x"), ("lam_x", sol.lam_x, nz, "lam_x_out"),
                                         ("lam_a", sol.lam_a, rows, "lam_a_out")):
                got, want = _array(ptr_, size), rec[ref]
                diff = np.abs(got - want).max() / max(1.0, np.abs(want).max())
                worst[key] = max(worst[key], diff)
                assert diff < 1e-10, (key, diff)
            active_slacks += int(np.any(rec["x"][6 * N:] > 0.0))
            assert data_s.value >= 0.0 and solve_s.value >= 0.0
            times.append((data_s.value, solve_s.value, *rec["py_s"]))
    finally:
        lib.nm_qp_free(qp)
    data_mean, solve_mean, py_data, py_solve = np.mean(times, axis=0) * 1e6
    print(f"{name} N={N}: largest differences {worst}, steps with active slacks {active_slacks}, mean data "
          f"{data_mean:.0f} us, solve {solve_mean:.0f} us (Python {py_data:.0f} us, {py_solve:.0f} us)")
    if name == "tight_torque":
        assert active_slacks > 10  # the slack loop really ran
    assert len(records) == STEPS[N]


def test_warm_start_variants_and_failures(lib, loop):
    """Perturbed warm starts (wrong active sets, soft duals that guess wrong rows, NaN) and
    non-finite parameters: the same answers or the same failures as Python."""
    _, config, ctl, records = loop
    path = ctl.solve_path
    N = config.horizon
    qp, _ = _native_qp(lib, config)
    nz, rows = 12 * N, row_count(N)
    sol = Solution()
    t = ctypes.c_double()
    rng = np.random.default_rng(5)
    failures = 0
    try:
        for i, rec in enumerate(records[::10]):
            p, lam_x, lam_a = rec["p"].copy(), rec["lam_x"].copy(), rec["lam_a"].copy()
            kind = i % 4
            if kind == 0:
                lam_x = rng.choice([-1.0, 0.0, 1.0], size=nz)
            elif kind == 1:
                lam_a[rows - 2 * NT * N:] = rng.choice([-1.0, 0.0, 1.0], size=2 * NT * N)
            elif kind == 2:
                lam_a[rows - 1] = np.nan
            else:
                p[3] = np.nan
            want, _ = path.solve(p, (rec["z"], lam_x, lam_a))
            lib.nm_qp_solve(qp, ptr(p), ptr(lam_x), ptr(lam_a), ctypes.byref(sol), ctypes.byref(t), ctypes.byref(t))
            assert bool(sol.success) == want.success, (sol.status, want.return_status)
            if want.success:
                assert sol.status.decode() == want.return_status and sol.iterations == want.iterations
                got = _array(sol.x, nz)
                assert np.abs(got - want.x).max() < 1e-10 * max(1.0, np.abs(want.x).max())
            else:
                assert sol.status.decode().startswith(want.return_status.split("; qpOASES")[0])
                assert np.isnan(_array(sol.x, nz)).all()
                failures += 1
    finally:
        lib.nm_qp_free(qp)
    assert failures >= 2  # NaN parameters (most of them show in the gradient)
