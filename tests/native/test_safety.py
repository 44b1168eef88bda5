"""nm_safety.c against fmu_controller/safety.py: the same inputs into both, the outputs bit for bit
(NaN equal to NaN, the sign of zero included) on random states inside, on and outside V, with
NaN, infinities and zero velocities."""

from __future__ import annotations

import ctypes

import numpy as np
import pytest

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")

from fmu_controller import safety as S
from fmu_controller.mpc_result import MotorCommand
from tests.native.c_types import ctypes_struct
from tests.native.native_lib import build_library, ptr

D5 = ctypes.c_double * 5


Bounds = ctypes_struct("nm_bounds")
Command = ctypes_struct("nm_command")


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    lib = build_library(tmp_path_factory.mktemp("safety"), ["nm_safety.c"])
    P = ctypes.POINTER(ctypes.c_double)
    B, C = ctypes.POINTER(Bounds), ctypes.POINTER(Command)
    lib.nm_violation.restype = ctypes.c_double
    lib.nm_violation.argtypes = [B, P, P, P, ctypes.c_int]
    lib.nm_shield.restype = ctypes.c_double
    lib.nm_shield.argtypes = [B, C, C, C]
    lib.nm_brake_decel.restype = ctypes.c_double
    lib.nm_brake_decel.argtypes = [B]
    lib.nm_brake_ticks.argtypes = [P, P, ctypes.c_double, ctypes.c_double, ctypes.c_long, P, P]
    lib.nm_all_finite.argtypes = [P, ctypes.c_int]
    lib.nm_viable_stream.argtypes = [B, ctypes.c_int, P, P]
    return lib


def same(a, b) -> bool:
    """Bit-equal arrays up to the NaN payload."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and np.array_equal(a, b, equal_nan=True) and np.array_equal(np.signbit(a[~np.isnan(a)]),
                                                                                           np.signbit(b[~np.isnan(b)]))


def random_bounds(rng: np.random.Generator) -> S.MotionBounds:
    t_max = rng.uniform(1.0, 300.0, 5)
    t_min = -t_max if rng.random() < 0.5 else t_max - rng.uniform(0.5, 2.0 * t_max)
    v_max = rng.uniform(1.0, 20.0, 5)
    v_min = -v_max if rng.random() < 0.5 else -rng.uniform(1.0, 20.0, 5)
    a_max = rng.uniform(1.0, 20.0, 5)
    a_min = -a_max if rng.random() < 0.5 else -rng.uniform(1.0, 20.0, 5)
    dt = float(rng.choice([0.01, 0.005, 0.02]))
    f = rng.uniform(1.0, 3.0)
    c_up, c_low = np.maximum(f * v_max / -a_min, dt / 2), np.maximum(f * -v_min / a_max, dt / 2)
    if rng.random() < 0.3:  # a range so short that the braking rows cut the velocity range
        t_min = t_max - rng.uniform(0.01, 1.0, 5)
    return S.MotionBounds(theta_min=t_min, theta_max=t_max, theta_dot_min=v_min, theta_dot_max=v_max,
                          theta_ddot_min=a_min, theta_ddot_max=a_max, c_up=c_up, c_low=c_low, dt_s=dt)


def c_bounds(lib, b: S.MotionBounds) -> Bounds:
    out = Bounds(theta_min=D5(*b.theta_min), theta_max=D5(*b.theta_max), v_min=D5(*b.theta_dot_min),
                 v_max=D5(*b.theta_dot_max), a_min=D5(*b.theta_ddot_min), a_max=D5(*b.theta_ddot_max),
                 c_up=D5(*b.c_up), c_low=D5(*b.c_low), dt=b.dt_s)
    lib.nm_bounds_derive(ctypes.byref(out))
    return out


SPECIAL = (np.nan, np.inf, -np.inf, 0.0, -0.0)


def random_values(rng, lo, hi, shape, special=0.1) -> np.ndarray:
    """Values spread over and beyond [lo, hi], some exactly on the bounds, some special."""
    lo, hi = np.broadcast_to(lo, shape), np.broadcast_to(hi, shape)
    span = hi - lo
    x = rng.uniform(lo - 0.3 * span, hi + 0.3 * span)
    pick = rng.random(shape)
    x = np.where(pick < 0.05, lo, np.where(pick < 0.1, hi, x))
    x = np.where((pick > 0.1) & (pick < 0.15), 0.0, x)
    if special:
        bad = rng.random(shape) < special
        x = np.where(bad, rng.choice(SPECIAL, size=shape), x)
    return x


def random_state(rng, b, shape=(5,), special=0.1):
    if rng.random() < 0.3:
        special = 0.0
    theta = random_values(rng, b.theta_min, b.theta_max, shape, special)
    v = random_values(rng, b.theta_dot_min, b.theta_dot_max, shape, special)
    if rng.random() < 0.3:  # inside V
        v = np.clip(np.nan_to_num(v), *b.viable_velocity_range())
        lo, hi = b.position_range(v)
        theta = lo + rng.random(shape) * (hi - lo) if rng.random() < 0.7 else np.where(rng.random(shape) < 0.5, lo, hi)
    return theta, v


N_CASES = 3000


def cases(seed):
    rng = np.random.default_rng(seed)
    for _ in range(N_CASES):
        b = random_bounds(rng)
        yield rng, b


def test_derived_range(lib):
    for _, b in cases(1):
        cb = c_bounds(lib, b)
        lo, hi = b.viable_velocity_range()
        assert same(cb.v_lo, lo) and same(cb.v_hi, hi)


def test_violation(lib):
    for rng, b in cases(2):
        cb = c_bounds(lib, b)
        count = int(rng.choice([1, 1, 3, 10]))
        shape = (5,) if count == 1 else (count, 5)
        theta, v = random_state(rng, b, shape)
        acc = random_values(rng, b.theta_ddot_min, b.theta_ddot_max, shape, 0.05) if rng.random() < 0.5 else None
        want = S.violation(b, theta, v, acc)
        theta, v = np.ascontiguousarray(theta), np.ascontiguousarray(v)
        got = lib.nm_violation(ctypes.byref(cb), ptr(theta), ptr(v), None if acc is None else ptr(acc), count)
        assert same(got, want), (theta, v, acc, got, want)
        if count > 1 and np.isfinite(want):  # the one-state path of each state too
            for k in range(count):
                w1 = S.violation(b, theta[k], v[k], None if acc is None else acc[k])
                g1 = lib.nm_violation(ctypes.byref(cb), ptr(theta[k].copy()), ptr(v[k].copy()),
                                      None if acc is None else ptr(acc[k].copy()), 1)
                assert same(g1, w1)


def test_violation_is_not_trivial(lib):
    rng = np.random.default_rng(3)
    b = random_bounds(rng)
    cb = c_bounds(lib, b)
    theta = np.array(b.theta_max) + 0.5
    v = np.zeros(5)
    got = lib.nm_violation(ctypes.byref(cb), ptr(theta), ptr(v), None, 1)
    assert got == S.violation(b, theta, v) and got > 0.5 - 1e-12


def _check_state_map(lib, seed: int, python, c_name: str) -> None:
    """A (theta, v) -> (theta, v) function of safety.py against its C twin on random states."""
    for rng, b in cases(seed):
        cb = c_bounds(lib, b)
        theta, v = random_state(rng, b)
        want_t, want_v = python(b, theta, v)
        got_t, got_v = np.empty(5), np.empty(5)
        getattr(lib, c_name)(ctypes.byref(cb), ptr(theta), ptr(v), ptr(got_t), ptr(got_v))
        assert same(got_t, want_t) and same(got_v, want_v), (theta, v, got_t, want_t, got_v, want_v)


def test_project_state(lib):
    _check_state_map(lib, 4, S.project_state, "nm_project_state")


def test_stop_step(lib):
    for rng, b in cases(5):
        cb = c_bounds(lib, b)
        theta, v = random_state(rng, b)
        if rng.random() < 0.2:  # velocities that stop within the step, or exactly so
            v = rng.uniform(-1.0, 1.0, 5) * np.abs(b.theta_ddot_min) * b.dt_s * rng.choice([0.5, 1.0, 1.0000001])
        want = S.stop_step(b, theta, v)
        got = Command()
        lib.nm_stop_step(ctypes.byref(cb), ptr(theta), ptr(v), ctypes.byref(got))
        assert same(got.theta, want.theta_rad), (theta, v)
        assert same(got.theta_dot, want.theta_dot_rad_s), (theta, v)
        assert same(got.theta_ddot, want.theta_ddot_rad_s2), (theta, v)


def test_coast_step(lib):
    _check_state_map(lib, 6, S.coast_step, "nm_coast_step")


def test_shield(lib):
    for rng, b in cases(7):
        cb = c_bounds(lib, b)
        theta, v = random_state(rng, b)
        a = random_values(rng, b.theta_ddot_min, b.theta_ddot_max, (5,), 0.1 if rng.random() < 0.5 else 0.0)
        command = MotorCommand(theta_rad=theta, theta_dot_rad_s=v, theta_ddot_rad_s2=a)
        c_cmd = Command(D5(*theta), D5(*v), D5(*a))
        if rng.random() < 0.4:
            fallback, c_fb = command, ctypes.byref(c_cmd)
        else:
            ft, fv = random_state(rng, b, special=0.3)
            fa = random_values(rng, b.theta_ddot_min, b.theta_ddot_max, (5,), 0.3)
            fallback = MotorCommand(theta_rad=ft, theta_dot_rad_s=fv, theta_ddot_rad_s2=fa)
            c_fb = ctypes.byref(Command(D5(*ft), D5(*fv), D5(*fa)))
        want, want_change = S.shield(b, command, fallback)
        got = Command()
        got_change = lib.nm_shield(ctypes.byref(cb), ctypes.byref(c_cmd), c_fb, ctypes.byref(got))
        assert same(got_change, want_change)
        assert same(got.theta, want.theta_rad) and same(got.theta_dot, want.theta_dot_rad_s)
        assert same(got.theta_ddot, want.theta_ddot_rad_s2)


def test_brake_decel(lib):
    for _, b in cases(8):
        assert same(lib.nm_brake_decel(ctypes.byref(c_bounds(lib, b))), S.brake_decel(b))


def test_brake_ticks(lib):
    rng = np.random.default_rng(9)
    for _ in range(N_CASES):
        decel, dt = rng.uniform(0.5, 20.0), float(rng.choice([0.01, 0.005]))
        theta = rng.uniform(-100, 100, 5)
        v = rng.uniform(-15, 15, 5) * rng.choice([1.0, 0.01, 1e-4], 5)
        pick = rng.random(5)
        v = np.where(pick < 0.1, 0.0, np.where(pick < 0.15, -0.0, v))
        v = np.where((pick > 0.15) & (pick < 0.2), decel * dt * rng.integers(1, 50, 5), v)  # whole ticks
        if rng.random() < 0.2:
            v = np.where(rng.random(5) < 0.3, rng.choice(SPECIAL, 5), v)
            theta = np.where(rng.random(5) < 0.2, rng.choice(SPECIAL, 5), theta)
        ticks = int(rng.choice([0, 1, 2, 5, 30, 10 ** 9, -3, int(rng.integers(0, 400))]))
        want_t, want_v = S.brake_ticks(theta, v, decel, dt, ticks)
        got_t, got_v = np.empty(5), np.empty(5)
        lib.nm_brake_ticks(ptr(theta), ptr(v), decel, dt, ticks, ptr(got_t), ptr(got_v))
        assert same(got_t, want_t) and same(got_v, want_v), (theta, v, decel, dt, ticks)


def test_brake_ticks_is_the_braking_law(lib):
    """The closed form against the law run tick by tick (so a wrong closed form in both would show)."""
    theta, v = np.array([0.0, 1.0, -2.0, 3.0, 0.5]), np.array([3.3, -1.05, 0.0, 0.1, -7.77])
    decel, dt = 10.0, 0.01
    t_run, v_run = theta.copy(), v.copy()
    for ticks in range(0, 120):
        got_t, got_v = np.empty(5), np.empty(5)
        lib.nm_brake_ticks(ptr(theta), ptr(v), decel, dt, ticks, ptr(got_t), ptr(got_v))
        np.testing.assert_allclose(got_t, t_run, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got_v, v_run, rtol=1e-12, atol=1e-12)
        a = np.clip(-v_run / dt, -decel, decel)
        t_run, v_run = t_run + v_run * dt + a * dt * dt / 2, v_run + a * dt


def test_viable_stream(lib):
    for rng, b in cases(10):
        cb = c_bounds(lib, b)
        count = int(rng.integers(1, 18))
        theta, v = random_state(rng, b, (count, 5))
        want_t, want_v = S.viable_stream(b, theta, v)
        got_t, got_v = np.ascontiguousarray(theta).copy(), np.ascontiguousarray(v).copy()
        lib.nm_viable_stream(ctypes.byref(cb), count, ptr(got_t), ptr(got_v))
        assert same(got_t, want_t) and same(got_v, want_v)


def test_all_finite(lib):
    rng = np.random.default_rng(11)
    for _ in range(500):
        x = rng.normal(size=int(rng.integers(1, 40)))
        if rng.random() < 0.6:
            x[rng.integers(0, x.size)] = rng.choice([np.nan, np.inf, -np.inf])
        assert bool(lib.nm_all_finite(ptr(x), x.size)) == S.all_finite(x)


def test_brake_decel_nan(lib):
    """Python's max keeps its first argument against a NaN second one; numpy's max propagates NaN."""
    rng = np.random.default_rng(12)
    for where in ("a_min", "a_max", "both"):
        b = random_bounds(rng)
        a_min, a_max = b.theta_ddot_min.copy(), b.theta_ddot_max.copy()
        if where in ("a_min", "both"):
            a_min[2] = np.nan
        if where in ("a_max", "both"):
            a_max[4] = np.nan
        b = S.MotionBounds(theta_min=b.theta_min, theta_max=b.theta_max, theta_dot_min=b.theta_dot_min,
                           theta_dot_max=b.theta_dot_max, theta_ddot_min=a_min, theta_ddot_max=a_max, c_up=b.c_up,
                           c_low=b.c_low, dt_s=b.dt_s)
        assert same(lib.nm_brake_decel(ctypes.byref(c_bounds(lib, b))), S.brake_decel(b))


def test_shield_unbounded_positions(lib):
    """With infinite position bounds a fallback's inf shows as np.nan_to_num's largest float."""
    rng = np.random.default_rng(13)
    for _ in range(300):
        b = random_bounds(rng)
        t_max, t_min = b.theta_max.copy(), b.theta_min.copy()
        t_max[rng.random(5) < 0.5], t_min[rng.random(5) < 0.5] = np.inf, -np.inf
        b = S.MotionBounds(theta_min=t_min, theta_max=t_max, theta_dot_min=b.theta_dot_min,
                           theta_dot_max=b.theta_dot_max, theta_ddot_min=b.theta_ddot_min,
                           theta_ddot_max=b.theta_ddot_max, c_up=b.c_up, c_low=b.c_low, dt_s=b.dt_s)
        cb = c_bounds(lib, b)
        theta = np.where(rng.random(5) < 0.5, np.nan, rng.uniform(-5, 5, 5))
        v, a = rng.uniform(-1, 1, 5), rng.uniform(-1, 1, 5)
        ft = rng.choice([np.inf, -np.inf, np.nan, 1.0], 5)
        command = MotorCommand(theta_rad=theta, theta_dot_rad_s=v, theta_ddot_rad_s2=a)
        fallback = MotorCommand(theta_rad=ft, theta_dot_rad_s=v, theta_ddot_rad_s2=a)
        want, want_change = S.shield(b, command, fallback)
        got = Command()
        c_fb = Command(D5(*ft), D5(*v), D5(*a))
        got_change = lib.nm_shield(ctypes.byref(cb), ctypes.byref(Command(D5(*theta), D5(*v), D5(*a))),
                                   ctypes.byref(c_fb), ctypes.byref(got))
        assert same(got_change, want_change) and same(got.theta, want.theta_rad)
