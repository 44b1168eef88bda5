"""nm_supervisor.c against fmu_controller/supervisor.py: both driven by the same random sequences of
observe() calls (fresh, stale, older and absent echoes, unknown and unreachable points, plan ages,
torque runs, stalled motors, motor gaps, tracking breaches, invalid measurements, resets), fault,
fault_step and reason compared after every call.

nm_tip_position is nm_kinematics.c's (tested on its own against plant_models.kinematics)."""

from __future__ import annotations

import ctypes
import re
from pathlib import Path

import numpy as np
import pytest

from fmu_controller.supervisor import FaultCode, PlanPoint, Supervisor, SupervisorConfig
from plant_models import kinematics as K
from plant_models.paths.piecewise import PiecewiseCubic
from tests.native.c_types import ctypes_struct
from tests.native.native_lib import NATIVE_DIR, build_library
from tests.native.test_path import CPath, c_path

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")

HERE = Path(__file__).resolve().parent
ERR_LEN = int(re.search(r"#define NM_ERR_LEN (\d+)", (NATIVE_DIR / "nm_types.h").read_text()).group(1))
D5 = ctypes.c_double * 5
D6 = ctypes.c_double * 6


Config = ctypes_struct("nm_supervisor_config")
Echo = ctypes_struct("nm_echo")
Point = ctypes_struct("nm_plan_point")
Sup = ctypes_struct("nm_supervisor")


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    out = tmp_path_factory.mktemp("supervisor")
    sizes = out / "sizes.c"  # the struct sizes C sees, to check the ctypes mirrors above against
    sizes.write_text('#include "nm_types.h"\nsize_t sizeof_supervisor(void) { return sizeof(nm_supervisor); }\n'
                     'size_t sizeof_plan_point(void) { return sizeof(nm_plan_point); }\n')
    from fmu_controller.native_constants import HEADER_NAME, header_text

    (out / HEADER_NAME).write_text(header_text())
    lib = build_library(out, ["nm_supervisor.c", "nm_path.c", "nm_safety.c", "nm_kinematics.c", sizes], include=[out])
    for name, mirror in (("sizeof_supervisor", Sup), ("sizeof_plan_point", Point)):
        getattr(lib, name).restype = ctypes.c_size_t
        assert getattr(lib, name)() == ctypes.sizeof(mirror), name
    P = ctypes.POINTER(ctypes.c_double)
    lib.nm_supervisor_init.argtypes = [ctypes.POINTER(Sup), ctypes.POINTER(Config), ctypes.POINTER(CPath),
                                       ctypes.c_double]
    lib.nm_supervisor_reset.argtypes = [ctypes.POINTER(Sup)]
    lib.nm_supervisor_observe.restype = ctypes.c_int
    lib.nm_supervisor_observe.argtypes = [ctypes.POINTER(Sup), ctypes.c_long, P, P, Echo, ctypes.POINTER(Point),
                                          ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_long]
    lib.nm_tip_position.argtypes = [P, P]
    return lib


def test_stub_is_tip_position(lib):
    rng = np.random.default_rng(0)
    for _ in range(500):
        theta = rng.uniform(-1, 1, 5) * [280, 55, 47, 74, 74]
        got = (ctypes.c_double * 3)()
        lib.nm_tip_position(D5(*theta), got)
        # np.arcsin is numpy's own kernel, not libm's asin: they differ in the last bit now and then
        np.testing.assert_allclose(np.array(got), K.tip_position_np(theta), rtol=1e-12, atol=1e-16)


def test_printf_formats_as_python():
    """The reasons' number formats: C's snprintf gives Python's format() but for NaN ("-nan")."""
    libc = ctypes.CDLL(None)
    libc.snprintf.argtypes = [ctypes.c_char_p, ctypes.c_size_t, ctypes.c_char_p, ctypes.c_double]
    rng = np.random.default_rng(1)
    values = [0.001234, 1e-05, 12345.6, 0.0005, 9.9995, 0.125, 2.675, 0.005, 1.005, 999.5, 0.9995, 1e16, 1e-300,
              5e-324, 1.7976931348623157e308, 0.0, -0.0, np.inf, -np.inf, 100000.0, 1000000.0, 0.0001, 0.00001234]
    values += list(10.0 ** rng.uniform(-12, 12, 3000) * rng.choice([-1, 1], 3000))
    values += list(np.round(rng.uniform(0, 100, 1000), 3))  # decimal halves such as x.xx5
    buf = ctypes.create_string_buffer(400)
    for x in values:
        for spec in (".3g", "g", ".2f", ".3f"):
            libc.snprintf(buf, 400, f"%{spec}".encode(), float(x))
            assert buf.value.decode() == format(float(x), spec), (x, spec)


def staircase(thetas: np.ndarray) -> PiecewiseCubic:
    """A path constant on each segment, at the tip of thetas[i] on [i/K, (i+1)/K): the plan point
    of xi = i/K then has a tracking error of exactly its measured tip's distance to that tip."""
    count = len(thetas)
    coef = np.zeros((count, 4, 3))
    coef[:, 0, :] = K.tip_position_np(thetas)
    return PiecewiseCubic(np.linspace(0.0, 1.0, count + 1), coef, shape="waypoints", closed=False)


def random_config(rng) -> SupervisorConfig:
    return SupervisorConfig(enabled=bool(rng.random() < 0.95), tracking_error_m=float(rng.uniform(2e-4, 3e-3)),
                            motor_gap_rad=float(rng.choice([rng.uniform(0.02, 1.0), 1.0])),
                            motion_share=float(rng.choice([rng.uniform(0.2, 1.0), 0.9, 1.0])),
                            torque_limit_mnm=float(rng.uniform(0.5, 4.3)), torque_steps=int(rng.integers(1, 9)),
                            echo_age_steps=int(rng.integers(1, 16)),
                            stale_rate=float(rng.choice([rng.uniform(0.05, 1.0), 0.5, 0.3])))


def c_config(cfg: SupervisorConfig) -> Config:
    return Config(int(cfg.enabled), cfg.tracking_error_m, cfg.motor_gap_rad, cfg.motion_share, cfg.torque_limit_mnm,
                  cfg.torque_steps, cfg.echo_age_steps, cfg.stale_rate)


def run(lib, rng, steps: int, seen: dict) -> None:
    cfg = random_config(rng)
    dt = float(rng.choice([0.01, 0.005, 0.02]))
    # the plan: a smooth motor trajectory; some motors planned still, some fast
    speed = rng.uniform(-3.0, 3.0, 5) * (rng.random(5) < 0.7)
    incs = np.cumsum(np.zeros((steps, 5)), axis=0) + speed * dt * (1 + 0.2 * rng.standard_normal((steps, 5)))
    plan = rng.uniform(-10, 10, 5) + np.cumsum(incs, axis=0)
    path = staircase(plan)
    cp, keep = c_path(path)
    py = Supervisor(cfg, path, dt)
    c = Sup()
    lib.nm_supervisor_init(ctypes.byref(c), ctypes.byref(c_config(cfg)), ctypes.byref(cp), dt)

    lock_step = rng.random() < 0.2                 # no echoes at all
    stall = int(rng.integers(0, 5)) if rng.random() < 0.3 else -1
    stall_from = int(rng.integers(0, steps))
    noise = float(10.0 ** rng.uniform(-4, -0.5))     # measured against planned, rad
    p_stale, p_tau_over = rng.uniform(0.0, 0.7), rng.uniform(0.0, 0.4)
    rare = rng.uniform(0.0, 0.02)
    last = (int(rng.integers(0, 3)), 0)
    theta_meas = plan[0].copy()
    for k in range(steps):
        if rng.random() < 0.003:
            py.reset()
            lib.nm_supervisor_reset(ctypes.byref(c))
        # the echo
        r = rng.random()
        if lock_step:
            echo = None
        elif r < p_stale:
            echo = last if rng.random() < 0.8 else (last[0] - int(rng.integers(0, 3)), last[1] - int(rng.integers(0, 3)))
        elif r < p_stale + 0.1:
            echo = (last[0], last[1] + int(rng.integers(1, 4)))
        else:
            echo = (last[0] + int(rng.integers(1, 3)), int(rng.integers(0, 17)))
        if echo is not None and echo > last:
            last = echo
        if echo is None and rng.random() < 0.01:
            echo = None
        point_known = not (echo is not None and rng.random() < rare)
        unreachable = echo is not None and rng.random() < rare
        # without an echo Python has no step to name (echo[0] of None raises): the controller gives none
        plan_age = None if echo is None or rng.random() < 0.3 else int(rng.choice([0, 1, 2, rng.integers(0, cfg.echo_age_steps + 3)]))
        # the measurement: the planned motors plus noise, a stalled motor that stops moving
        target = plan[k] + noise * rng.standard_normal(5)
        moved = theta_meas + incs[k] + 0.1 * noise * rng.standard_normal(5)
        theta_meas = np.where(rng.random(5) < 0.5, target, moved)
        if stall >= 0 and k >= stall_from:
            theta_meas[stall] = plan[stall_from, stall]
        meas = theta_meas.copy()
        if rng.random() < rare:
            meas[rng.integers(0, 5)] = rng.choice([np.nan, np.inf, -np.inf])
        give_meas = rng.random() > rare
        limit = cfg.torque_limit_mnm
        tau = rng.uniform(-0.9, 0.9, 6) * limit
        if rng.random() < p_tau_over:
            tau[rng.integers(0, 6)] = limit * rng.choice([rng.uniform(1.0, 2.0), -rng.uniform(1.0, 2.0), 1.0])
        if rng.random() < rare:
            tau[rng.integers(0, 6)] = rng.choice([np.nan, np.inf, -np.inf])
        give_tau = rng.random() > 0.1
        xi = float(path.knots[k])
        inc = incs[k] if rng.random() < 0.95 else None
        if inc is not None and rng.random() < rare:
            inc = inc.copy()
            inc[rng.integers(0, 5)] = rng.choice([np.nan, np.inf])
        point = PlanPoint(theta=plan[k].copy(), xi=xi, increment=inc) if rng.random() > rare else None

        want = py.observe(k, theta_meas=meas if give_meas else None, tau_meas=tau if give_tau else None, echo=echo,
                          point=point, point_known=point_known, unreachable=unreachable, plan_age=plan_age)
        c_point = None if point is None else Point(D5(*point.theta), point.xi, int(inc is not None),
                                                   D5(*(inc if inc is not None else np.zeros(5))))
        c_echo = Echo(0, 0, 0) if echo is None else Echo(1, *echo)
        got = lib.nm_supervisor_observe(ctypes.byref(c), k, D5(*meas) if give_meas else None,
                                        D6(*tau) if give_tau else None, c_echo,
                                        None if c_point is None else ctypes.byref(c_point), int(point_known),
                                        int(unreachable), int(plan_age is not None),
                                        0 if plan_age is None else plan_age)
        where = (k, echo, cfg)
        assert got == int(want) == c.fault, where
        assert c.fault_step == (-1 if py.fault_step is None else py.fault_step), where
        assert c.reason.decode() == py.reason, where
        if py.fault != FaultCode.NONE and py.reason not in seen.setdefault(py.fault, set()):
            seen[py.fault].add(py.reason)


def test_observe_sequences(lib):
    rng = np.random.default_rng(2)
    seen: dict = {}
    for _ in range(600):
        run(lib, rng, int(rng.integers(5, 300)), seen)
    # every check tripped, most several ways
    assert set(seen) == set(FaultCode) - {FaultCode.NONE}, seen.keys()
    texts = [r for rs in seen.values() for r in rs]
    for part in ("which this controller has not stored", "past the plan's end", "plans sent after step",
                 "echo age", "stale rate", "torque nan", "torque inf", "of its planned motion", "motor gap",
                 "tracking error"):
        assert any(part in r for r in texts), part
