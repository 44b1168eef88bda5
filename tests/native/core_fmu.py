"""TendonMpcNative.fmu driven through its FMI 2.0 interface alone (fmpy's FMU2Slave), and the safety
properties every step's outputs must have, stated from the FMU's own parameters and outputs.

Nothing here reads the controller's Python twin or its C structs: the properties are the FMU's
contract (docs/variables.md), so they hold whatever implements it.

Properties of one step (:func:`violations`), on the command (point 0) and every streamed plan
point j = 1..PLAN_POINTS-1:

- finite: every command and plan value is a number;
- box: |theta| <= theta_max, |theta_dot| <= theta_dot_max, |theta_ddot_cmd| <= theta_ddot_max;
- stop: braking at brake_decel (0 < brake_decel <= theta_ddot_max) from the point comes to rest
  inside the position bounds: |theta + theta_dot |theta_dot| / (2 brake_decel)| <= theta_max;
- plan: consecutive points are one step of a double integrator apart (constant acceleration over
  the step: theta' - theta = dt (v + v') / 2) with |v' - v| <= theta_ddot_max dt;
- command (given the previous step's command, when the robot applied it exactly): the same
  relation from the previous command to this one, and theta_dot_cmd - previous = theta_ddot_cmd dt.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from hypothesis import HealthCheck

from cosim.paper.scenarios import start_posture_rad
from plant_models.contract import PLAN_POINTS
from plant_models.params import MOTOR_NAMES, STEP_S, TORQUE_NAMES

DT = STEP_S
#: Rounding allowed on the bounds (relative to the largest bound) and on the plan's kinematics.
#: The controller accepts a solver's answer up to its feasibility tolerance (1e-6).
BOUND_TOL = 1e-9
KINEMATIC_TOL = 1e-6
#: Where every instance starts (the tip on the path's start) and plausible measured torques
#: (mN.m, below the supervisor's limit).
START = np.array(start_posture_rad())
CLEAN_TAU = np.full(6, 0.1)
#: hypothesis settings of every property test: a fixed set of examples, the same in every run
#: (derandomize, no example database), never judged by wall time (a loaded machine is slow).
CASES = dict(derandomize=True, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])


@dataclass
class Step:
    """One step's outputs: the command, the streamed plan with the command as its point 0."""

    theta: np.ndarray          # (5,) theta_cmd_*
    theta_dot: np.ndarray      # (5,)
    theta_ddot: np.ndarray     # (5,)
    plan_theta: np.ndarray     # (PLAN_POINTS, 5), row 0 the command
    plan_theta_dot: np.ndarray
    brake_decel: float
    xi: float
    status: int
    fault: int
    cmd_step: int
    halted: bool
    cmd_valid: bool


class CoreFmu:
    """One initialized instance of the native controller FMU (an unpacked directory)."""

    def __init__(self, unzip: Path, model_description: Any, parameters: dict[str, Any] | None = None,
                 start: dict[str, float] | None = None) -> None:
        from fmpy.fmi2 import FMU2Slave

        md = model_description
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        self.fmu = FMU2Slave(guid=md.guid, unzipDirectory=str(unzip),
                             modelIdentifier=md.coSimulation.modelIdentifier, instanceName="core")
        self.fmu.instantiate(loggingOn=False)
        self.fmu.setupExperiment(startTime=0.0)
        self.fmu.enterInitializationMode()
        for name, value in (parameters or {}).items():
            if isinstance(value, str):
                self.fmu.setString([self.vr[name]], [value])
            elif isinstance(value, int) and not isinstance(value, bool):
                self.fmu.setInteger([self.vr[name]], [value])
            else:
                self.fmu.setReal([self.vr[name]], [float(value)])
        for name, value in (start or {}).items():
            self.fmu.setReal([self.vr[name]], [float(value)])
        self.fmu.exitInitializationMode()
        vr = self.vr
        self._inputs = ([vr[f"theta_{m}"] for m in MOTOR_NAMES] + [vr[f"theta_dot_{m}"] for m in MOTOR_NAMES]
                        + [vr[f"tau_{m}"] for m in TORQUE_NAMES])
        per_motor = ("theta_cmd", "theta_dot_cmd", "theta_ddot_cmd")
        self._reals = ([vr[f"{stem}_{m}"] for stem in per_motor for m in MOTOR_NAMES]
                       + [vr[f"plan_theta_{m}_{j}"] for j in range(1, PLAN_POINTS) for m in MOTOR_NAMES]
                       + [vr[f"plan_theta_dot_{m}_{j}"] for j in range(1, PLAN_POINTS) for m in MOTOR_NAMES]
                       + [vr["brake_decel"], vr["xi"]])
        self.theta_max = np.array(self.fmu.getReal([vr[f"theta_max_{m}"] for m in MOTOR_NAMES]))
        self.theta_dot_max, self.theta_ddot_max = self.fmu.getReal([vr["theta_dot_max"], vr["theta_ddot_max"]])
        self.k = 0

    def step(self, theta, theta_dot, tau, *, valid: bool = True, echo: tuple[int, int] | None = None) -> Step:
        """One doStep with these measurements; ``echo`` (applied_step, applied_point), default the
        previous step's command (a lock-step robot)."""
        self.fmu.setReal(self._inputs, [float(x) for x in (*theta, *theta_dot, *tau)])
        ks, j = (self.k - 1, 0) if echo is None else echo
        self.fmu.setInteger([self.vr["applied_step"], self.vr["applied_point"]], [int(ks), int(j)])
        self.fmu.setBoolean([self.vr["state_valid"]], [bool(valid)])
        self.fmu.doStep(currentCommunicationPoint=self.k * DT, communicationStepSize=DT)
        self.k += 1
        r = np.array(self.fmu.getReal(self._reals))
        n, p = len(MOTOR_NAMES), (PLAN_POINTS - 1) * len(MOTOR_NAMES)
        theta_c, v_c, a_c = r[:n], r[n:2 * n], r[2 * n:3 * n]
        plan_t = np.vstack([theta_c, r[3 * n:3 * n + p].reshape(-1, n)])
        plan_v = np.vstack([v_c, r[3 * n + p:3 * n + 2 * p].reshape(-1, n)])
        status, fault, cmd_step = self.fmu.getInteger([self.vr[v] for v in ("status", "fault", "cmd_step")])
        halted, cmd_valid = self.fmu.getBoolean([self.vr["halted"], self.vr["cmd_valid"]])
        return Step(theta_c, v_c, a_c, plan_t, plan_v, float(r[-2]), float(r[-1]), status, fault, cmd_step,
                    bool(halted), bool(cmd_valid))

    def close(self) -> None:
        self.fmu.terminate()  # not freed: an instance per example, the process ends with the session


def violations(core: CoreFmu, out: Step, previous: Step | None = None) -> list[str]:
    """The properties of the module docstring this step breaks (empty: none); ``previous``: the
    command the robot applied exactly and measured as this step's state, to judge the command by."""
    values = np.concatenate([out.plan_theta.ravel(), out.plan_theta_dot.ravel(), out.theta_ddot])
    if not (np.all(np.isfinite(values)) and math.isfinite(out.brake_decel)):
        return ["finite"]
    bad = []
    t_max, v_max, a_max = core.theta_max, core.theta_dot_max, core.theta_ddot_max
    theta, v, decel = out.plan_theta, out.plan_theta_dot, out.brake_decel
    rounding = BOUND_TOL * float(np.max(t_max))
    if not 0.0 < decel <= a_max:
        bad.append("brake_decel")
    if np.any(np.abs(theta) > t_max + rounding):
        bad.append("box theta")
    if np.any(np.abs(v) > v_max + BOUND_TOL):
        bad.append("box theta_dot")
    if np.any(np.abs(out.theta_ddot) > a_max + BOUND_TOL):
        bad.append("box theta_ddot")
    if decel > 0.0 and np.any(np.abs(theta + v * np.abs(v) / (2.0 * decel)) > t_max + KINEMATIC_TOL):
        bad.append("stop")
    if np.any(np.abs(np.diff(theta, axis=0) - DT * (v[1:] + v[:-1]) / 2.0) > KINEMATIC_TOL):
        bad.append("plan position")
    if np.any(np.abs(np.diff(v, axis=0)) > a_max * DT + KINEMATIC_TOL):
        bad.append("plan velocity")
    if previous is not None:
        if np.any(np.abs(out.theta - previous.theta - DT * (out.theta_dot + previous.theta_dot) / 2.0)
                  > KINEMATIC_TOL):
            bad.append("command position")
        if np.any(np.abs(out.theta_dot - previous.theta_dot - out.theta_ddot * DT) > KINEMATIC_TOL):
            bad.append("command acceleration")
    return bad


def assert_safe(core: CoreFmu, out: Step, previous: Step | None = None, where: str = "") -> None:
    """Fail naming the step, its status and every property of :func:`violations` it breaks."""
    bad = violations(core, out, previous)
    assert not bad, f"{where}: step {core.k - 1} (status {out.status}) breaks {bad}"


def torque_model_file(path: Path, source: Path, tau_max_mnm: float) -> Path:
    """A copy of the torque model ``source`` (.npz, fmu_controller/torque_model.py's format) whose
    networks' output limit is ``tau_max_mnm``: finite, so the FMU accepts it, and far beyond the
    torque bound, so the QP's torque rows become too large to solve well."""
    with np.load(source, allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    arrays["tau_max_mnm"] = np.array(float(tau_max_mnm))
    np.savez(path, **arrays)
    return path
