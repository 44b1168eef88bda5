"""Garbage on every FMU input, one at a time and all together, for both FMUs (through fmpy),
the controller's tests once per controller FMU (TendonMpc and TendonMpcNative).

Garbage: NaN, +inf, -inf, +1e300, -1e300 and -0.0 (a valid number that must not be mistaken
for garbage); on the controller's Integer echo inputs (applied_step, applied_point) absurd steps
(-5, 2**31-1, a step in the future, -2**31) and points. Nothing may crash; what the FMU did must
show on an output (the controller's ``status``/``fallback_count``/``fault``, the plant's
``rejected_commands``/``clamped_commands``); the controller's commands and every streamed plan
point stay finite, inside the hard bounds and viable; the plant's state stays finite and its
torques inside the drive's saturation.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cosim.paper.scenarios import start_posture_rad
from fmu_controller import safety
from fmu_controller.controller_spec import CONTROLLER_INPUTS, CONTROLLER_OUTPUTS
from fmu_controller.mpc_config import MpcConfig
from fmu_controller.mpc_result import MpcStatus
from plant_models import plant_spec
from plant_models.contract import PLAN_POINTS, plan_theta_dot_name, plan_theta_name
from plant_models.params import MOTOR_NAMES, STEP_S, THETA_MAX_RAD
from plant_models.plant_params import PlantParams

pytestmark = pytest.mark.reliability

GARBAGE = {"nan": math.nan, "+inf": math.inf, "-inf": -math.inf, "+1e300": 1e300, "-1e300": -1e300, "-0.0": -0.0}
#: Inputs the MPC reads (the measured motor state); the measured torques tau_* only reach the supervisor.
STATE_INPUTS = tuple(f"theta_{m}" for m in MOTOR_NAMES) + tuple(f"theta_dot_{m}" for m in MOTOR_NAMES)
TAU_INPUTS = tuple(s.name for s in CONTROLLER_INPUTS if s.name not in STATE_INPUTS)
#: Outputs that must not depend on an unused input (the wall times naturally do).
DETERMINISTIC_OUTPUTS = tuple(s.name for s in CONTROLLER_OUTPUTS if s.name not in ("solve_time", "qp_time"))
#: The controller FMU's default bounds (the wrapper's parameter start values), as the MPC sees them.
BOUNDS = safety.MotionBounds.from_config(MpcConfig())
ROUNDING = 1e-9 * max(THETA_MAX_RAD)


class _Controller:
    """One TendonMpc instance on a perfect plant: the measurement is the previous command, and
    the echo names it (applied_step = the previous step, applied_point = 0: a lock-step plant)."""

    def __init__(self, slave, vr) -> None:
        self.slave, self.vr = slave, vr
        self.inputs = [vr[s.name] for s in CONTROLLER_INPUTS]
        self.theta = np.array(start_posture_rad())
        self.theta_dot = np.zeros(len(MOTOR_NAMES))
        self.k = 0
        self.statuses: list[int] = []

    def clean(self) -> dict[str, float]:
        values = dict(zip(STATE_INPUTS, list(self.theta) + list(self.theta_dot)))
        values.update({name: 0.1 for name in TAU_INPUTS})  # plausible torques, mN.m
        return values

    def step(self, overrides: dict[str, float] | None = None, echo: tuple[int, int] | None = None) -> dict[str, float]:
        values = self.clean()
        values.update(overrides or {})
        self.slave.setReal(self.inputs, [values[s.name] for s in CONTROLLER_INPUTS])
        echo = (self.k - 1, 0) if echo is None else echo
        self.slave.setInteger([self.vr["applied_step"], self.vr["applied_point"]], list(echo))
        self.slave.doStep(currentCommunicationPoint=self.k * STEP_S, communicationStepSize=STEP_S)
        self.k += 1
        names = list(DETERMINISTIC_OUTPUTS)
        out = dict(zip(names, self.slave.getReal([self.vr[n] for n in names])))
        status, fallbacks = self.slave.getInteger([self.vr["status"], self.vr["fallback_count"]])
        out.update(status=status, fallback_count=fallbacks)
        out["fault"] = self.slave.getInteger([self.vr["fault"]])[0]
        out["halted"] = self.slave.getBoolean([self.vr["halted"]])[0]
        self.statuses.append(status)
        cmd = lambda stem: np.array([out[f"{stem}_{m}"] for m in MOTOR_NAMES])  # noqa: E731
        theta, theta_dot, theta_ddot = cmd("theta_cmd"), cmd("theta_dot_cmd"), cmd("theta_ddot_cmd")
        assert np.all(np.isfinite(np.concatenate([theta, theta_dot, theta_ddot])))
        assert np.all(np.abs(theta) <= BOUNDS.theta_max + ROUNDING)
        assert np.all(np.abs(theta_dot) <= BOUNDS.theta_dot_max + ROUNDING)
        assert np.all(np.abs(theta_ddot) <= BOUNDS.theta_ddot_max + ROUNDING)
        assert safety.violation(BOUNDS, theta, theta_dot, theta_ddot) <= ROUNDING
        assert fallbacks == sum(s >= MpcStatus.FALLBACK_SHIFTED for s in self.statuses)
        # every streamed plan point too: the robot follows them when commands are lost
        for j in range(1, PLAN_POINTS):
            pt = np.array(self.slave.getReal([self.vr[plan_theta_name(m, j)] for m in MOTOR_NAMES]))
            pv = np.array(self.slave.getReal([self.vr[plan_theta_dot_name(m, j)] for m in MOTOR_NAMES]))
            assert safety.violation(BOUNDS, pt, pv) <= ROUNDING, j
        self.theta, self.theta_dot = theta, theta_dot
        return out


@pytest.mark.parametrize("anchor", ["plan", "measured"])
@pytest.mark.parametrize("label", list(GARBAGE))
def test_controller_survives_garbage_on_every_input_and_says_so(open_fmu, controller_fmu, label, anchor):
    """The optimizer's own handling (supervisor off: with it on, a huge state latches a stop,
    tested below)."""
    garbage = GARBAGE[label]
    non_finite = not math.isfinite(garbage)
    start = {n: v for n, v in zip(STATE_INPUTS, start_posture_rad())}
    with open_fmu(controller_fmu, inputs=start, velocity_anchor=anchor, supervisor=0) as victim_fmu, \
            open_fmu(controller_fmu, inputs=start, velocity_anchor=anchor, supervisor=0) as twin_fmu:
        victim, twin = _Controller(*victim_fmu), _Controller(*twin_fmu)
        for _ in range(3):
            assert victim.step() == twin.step()
        assert victim.statuses[-1] == MpcStatus.OK

        # The measured torques do not enter the MPC (only the supervisor): garbage there changes nothing.
        for name in TAU_INPUTS:
            assert victim.step({name: garbage}) == twin.step(), name
            assert victim.step() == twin.step()

        # The measured state: a non-finite value is INPUT_INVALID (brake, counted as a fallback),
        # a huge finite one is outside the viable set (projected or worse); -0.0 is a number.
        for name in STATE_INPUTS + ("all",):
            hit = {n: garbage for n in STATE_INPUTS + TAU_INPUTS} if name == "all" else {name: garbage}
            out = victim.step(hit)
            if non_finite:
                assert out["status"] == MpcStatus.INPUT_INVALID and out["s"] == 0.0, name
            elif label == "-0.0":
                assert out["status"] != MpcStatus.INPUT_INVALID, name
            elif anchor == "plan" and name.startswith("theta_dot_"):
                # Known gap: the plan anchor replaces the measured velocity without looking at it
                # (test_huge_measured_velocity_is_flagged_with_the_plan_anchor below).
                assert out["status"] != MpcStatus.INPUT_INVALID, name
            else:
                assert out["status"] >= MpcStatus.STATE_PROJECTED, name
            assert all(math.isfinite(v) for k, v in out.items() if k != "status"), name
            # Recovery: clean measurements are solved again within a few steps.
            recovered = [victim.step()["status"] for _ in range(3)]
            assert min(recovered) <= MpcStatus.BOUND_REPAIRED, (name, recovered)
        if non_finite:
            assert victim.statuses.count(MpcStatus.INPUT_INVALID) == len(STATE_INPUTS) + 1


#: Absurd echoes: a step in the past that was never sent, the Integer extremes, a step in the
#: future, a negative point, a point far past the plan's end.
ECHO_GARBAGE = [(-5, 0), (2**31 - 1, 0), (-2**31, 0), ("future", 0), ("last", -3), ("last", 2**31 - 1),
                ("last", 10_000)]


def _echo(ctl: "_Controller", echo):
    ks, j = echo
    ks = ctl.k + 5 if ks == "future" else ctl.k - 1 if ks == "last" else ks
    return ks, j


@pytest.mark.parametrize("echo", ECHO_GARBAGE, ids=[f"{a}/{b}" for a, b in ECHO_GARBAGE])
def test_garbage_echo_never_commands_outside_the_bounds_and_stops_under_supervision(open_fmu, controller_fmu, echo):
    start = {n: v for n, v in zip(STATE_INPUTS, start_posture_rad())}
    with open_fmu(controller_fmu, inputs=start) as fmu:
        ctl = _Controller(*fmu)
        for _ in range(3):
            assert ctl.step()["status"] == MpcStatus.OK
        out = ctl.step(echo=_echo(ctl, echo))  # _Controller.step asserts the bounds, every plan point too
        if echo[1] in (-3,) or echo[0] != "last":  # names no plan the controller sent
            assert out["status"] == MpcStatus.SUPERVISED_STOP and out["fault"] == 4
            for _ in range(PLAN_POINTS * 3):  # latched: brakes to a stop inside the bounds
                out = ctl.step(echo=_echo(ctl, echo))
                assert out["status"] == MpcStatus.SUPERVISED_STOP
            assert out["halted"] and np.all(ctl.theta_dot == 0.0)
        else:  # a point far past the plan's end: the braking continuation, judged like any point
            assert out["status"] in (MpcStatus.OK, MpcStatus.SUPERVISED_STOP)


@pytest.mark.parametrize("label", list(GARBAGE))
def test_garbage_with_the_supervisor_on_never_commands_outside_the_bounds(open_fmu, controller_fmu, label):
    """Every Real input in turn, then all with an absurd echo; a huge finite state latches a stop."""
    garbage = GARBAGE[label]
    start = {n: v for n, v in zip(STATE_INPUTS, start_posture_rad())}
    with open_fmu(controller_fmu, inputs=start) as fmu:
        ctl = _Controller(*fmu)
        for _ in range(3):
            ctl.step()
        for name in STATE_INPUTS + TAU_INPUTS:
            out = ctl.step({name: garbage})  # asserts the bounds
            if label in ("+1e300", "-1e300") and name in STATE_INPUTS[:5]:
                assert out["fault"] != 0 and out["status"] == MpcStatus.SUPERVISED_STOP, name
        for echo in ECHO_GARBAGE:
            ctl.step({n: garbage for n in STATE_INPUTS + TAU_INPUTS}, echo=_echo(ctl, echo))
        assert ctl.statuses[-1] == MpcStatus.SUPERVISED_STOP  # an echo naming no plan always trips


def test_huge_measured_velocity_is_flagged_with_the_plan_anchor(open_fmu, controller_fmu):
    start = {n: v for n, v in zip(STATE_INPUTS, start_posture_rad())}
    with open_fmu(controller_fmu, inputs=start, velocity_anchor="plan") as fmu:
        ctl = _Controller(*fmu)
        for _ in range(3):
            ctl.step()
        assert ctl.step({"theta_dot_R": 1e300})["status"] != MpcStatus.OK


PLANT_INPUTS = plant_spec.THETA_CMD_NAMES + plant_spec.THETA_DOT_CMD_NAMES
#: The drive saturates at tau_max; the measured torque adds sensor noise (std <= 0.065 mN.m).
TAU_LIMIT_MNM = 1e3 * PlantParams().tau_max_nm + 10 * max(PlantParams().tau_noise_std_mnm)


@pytest.mark.parametrize("label", list(GARBAGE))
def test_plant_survives_garbage_on_every_input_and_counts_it(open_fmu, label):
    garbage = GARBAGE[label]
    theta0 = dict(zip(MOTOR_NAMES, start_posture_rad()))
    params = {f"theta0_{m}": v for m, v in theta0.items()}
    clean = dict(zip(PLANT_INPUTS, list(theta0.values()) + [0.0] * len(MOTOR_NAMES)))
    with open_fmu("MicroIgesPlant", **params) as (slave, vr):
        inputs = [vr[n] for n in PLANT_INPUTS]
        outputs = [vr[n] for n in plant_spec.REAL_OUTPUT_NAMES]
        counters = [vr[n] for n in plant_spec.COUNTER_NAMES]
        k = 0

        def step(values: dict[str, float]) -> tuple[list[int], np.ndarray]:
            nonlocal k
            slave.setReal(inputs, [values[n] for n in PLANT_INPUTS])
            slave.doStep(currentCommunicationPoint=k * STEP_S, communicationStepSize=STEP_S)
            k += 1
            out = np.array(slave.getReal(outputs))
            assert np.all(np.isfinite(out))
            tau = out[plant_spec.REAL_OUTPUT_NAMES.index("tau_R"):][:6]
            assert np.all(np.abs(tau) <= TAU_LIMIT_MNM)
            return slave.getInteger(counters), out

        before, _ = step(clean)
        assert before == [0, 0]
        for name in PLANT_INPUTS + ("all",):
            hit = dict(clean)
            hit.update({n: garbage for n in PLANT_INPUTS} if name == "all" else {name: garbage})
            after, out = step(hit)
            rejected, clamped = after[0] - before[0], after[1] - before[1]
            if not math.isfinite(garbage):
                assert (rejected, clamped) == (1, 0), name
            elif abs(garbage) > 1.0:
                assert (rejected, clamped) == (0, 1), name
            else:  # -0.0: a valid command
                assert (rejected, clamped) == (0, 0), name
            for _ in range(2):  # back to the clean command; nothing more is counted
                before, out = step(clean)
            assert before == after, name
        theta = out[:len(MOTOR_NAMES)]
        assert np.all(np.abs(theta) <= np.asarray(THETA_MAX_RAD))
