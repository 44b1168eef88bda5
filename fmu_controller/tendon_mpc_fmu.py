"""TendonMpc.fmu: the paper's MPC as an FMI 2.0 co-simulation slave (thin pythonfmu wrapper).

Variables come from :mod:`fmu_controller.controller_spec`; the work is done by
:class:`fmu_controller.mpc.MpcController`. Nothing here decides anything about control: read the
inputs, call the core once per step, write the outputs.

The streamed plan (``plan_theta_*_j``, ``plan_theta_dot_*_j``), ``brake_decel``, ``cmd_step`` and the
supervisor's ``fault``/``fault_reason``/``halted`` are written from the step's result; the echo
inputs ``applied_step``/``applied_point`` are passed to the core as they come (it judges them).

Lifecycle: ``__init__`` only registers variables (pythonfmu runs it at build, instantiate and
reset). The solver is built and the torque model loaded in ``exit_initialization_mode``, where an
invalid parameter is rejected: the call fails with fmi2Error (fmi2Fatal under pythonfmu's native
library; :func:`plant_models.fmi_failure.reject_initialization` keeps it safe to free the
instance), the message naming the parameter, its value and the expectation.

After initialization the command holds the measured ``theta_*`` inputs as set during
initialization (0 if the importer set none), ``cmd_valid`` false: the plant slot holds. The
first ``doStep`` plans as soon as it sees ``state_valid`` true, so a master that exchanges
outputs to inputs once after initialization (OMSimulator) gets a real MPC step at t = 0, and one
that does not (every input 0/false, fmpy.ssp) gets a command-free step and the plan one step
later (docs/plant-interface.md, "Initialization"). A communication step of at most 1e-11 s is a
no-op (``plant_models.fixed_step``).
"""

from __future__ import annotations

import contextlib
import logging
from pathlib import Path
from typing import Iterator

import numpy as np
from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real
from pythonfmu.enums import Fmi2Status

import fmu_controller
from fmu_controller.controller_spec import (CONTROLLER_INPUTS, CONTROLLER_OUTPUTS, OUTPUT_START_VALUES, VARIABLES,
                                            config_from_parameters, supervisor_from_parameters)
from fmu_controller.errors import ControllerError, TorqueModelFileError
from fmu_controller.mpc import MpcController
from fmu_controller.torque_model import TorqueModel
from plant_models.contract import PLAN_POINTS, plan_theta_dot_name, plan_theta_name
from plant_models.fixed_step import refuse_step
from plant_models.fmi_failure import refused_step, reject_initialization
from plant_models.fmu_variables import pythonfmu_variable
from plant_models.params import MOTOR_NAMES, N_MOTORS, N_TORQUES

_DEFAULT_MODEL = Path(fmu_controller.__file__).with_name("data") / "torque_ann.npz"
_INDEX = {s.name: i for i, s in enumerate(CONTROLLER_OUTPUTS)}
_CMD = slice(_INDEX["theta_cmd_R"], _INDEX["theta_cmd_R"] + N_MOTORS)
_IN = {s.name: i for i, s in enumerate(CONTROLLER_INPUTS)}
_TAU = slice(_IN["tau_R"], _IN["tau_R"] + N_TORQUES)
# The streamed points j = 1..PLAN_POINTS-1 are contiguous, point-major: positions, then velocities.
_PLAN_THETA = slice(_INDEX[plan_theta_name(MOTOR_NAMES[0], 1)], _INDEX[plan_theta_name(MOTOR_NAMES[0], 1)]
                    + N_MOTORS * (PLAN_POINTS - 1))
_PLAN_THETA_DOT = slice(_INDEX[plan_theta_dot_name(MOTOR_NAMES[0], 1)],
                        _INDEX[plan_theta_dot_name(MOTOR_NAMES[0], 1)] + N_MOTORS * (PLAN_POINTS - 1))
assert _INDEX[plan_theta_name(MOTOR_NAMES[-1], PLAN_POINTS - 1)] == _PLAN_THETA.stop - 1
assert _INDEX[plan_theta_dot_name(MOTOR_NAMES[-1], PLAN_POINTS - 1)] == _PLAN_THETA_DOT.stop - 1


_ZERO = {"Real": 0.0, "Integer": 0, "Boolean": False, "String": ""}


def _initial_value(variable) -> float | int | bool | str:
    """A variable's value before anyone sets or computes it: its start, else the wrapper's own, else 0."""
    if variable.start is not None:
        return variable.start
    return OUTPUT_START_VALUES.get(variable.name, _ZERO[variable.type])


@contextlib.contextmanager
def _forwarded_to_fmu_log(slave: Fmi2Slave) -> Iterator[None]:
    """The controller package's log records (warnings, as its compile notices) also go to the FMU
    log for the block, with status ok: an importer that shows FMU logs but not this interpreter's
    logging sees them there (the fmpy master of ``cosim run`` shows the logging itself, live, and
    keeps FMU log messages of status ok out of its output)."""
    handler = logging.Handler()
    handler.emit = lambda record: slave.log(record.getMessage(), Fmi2Status.ok)
    logger = logging.getLogger("fmu_controller")
    logger.addHandler(handler)
    try:
        yield
    finally:
        logger.removeHandler(handler)


class TendonMpc(Fmi2Slave):
    author = "tendon-mpc-cosim"
    description = "Nonlinear MPC (real-time iteration) for the Micro-IGES tendon-driven surgical tool"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        # Real inputs and outputs live in two arrays (the step reads and writes them as slices);
        # every other variable (handshakes, counters, the fault reason, the parameters) in a dict.
        self._in = np.zeros(len(CONTROLLER_INPUTS))
        self._out = np.zeros(len(CONTROLLER_OUTPUTS))
        self._values = {v.name: _initial_value(v) for v in VARIABLES
                        if v.type != "Real" or v.causality == "parameter"}
        self._controller: MpcController | None = None
        self._rejected = "TendonMpc is not initialized"
        for i, s in enumerate(CONTROLLER_INPUTS):
            self.register_variable(Real(s.name, causality=Fmi2Causality.input, variability=Fmi2Variability.continuous,
                                        description=s.description, getter=lambda i=i: float(self._in[i]),
                                        setter=lambda v, i=i: self._in.__setitem__(i, v)))
        for i, s in enumerate(CONTROLLER_OUTPUTS):
            self.register_variable(Real(s.name, causality=Fmi2Causality.output, variability=Fmi2Variability.continuous,
                                        description=s.description, getter=lambda i=i: float(self._out[i])))
        for v in VARIABLES[len(CONTROLLER_INPUTS) + len(CONTROLLER_OUTPUTS):]:
            self.register_variable(pythonfmu_variable(v, self._values))

    def log(self, msg, status=Fmi2Status.ok, category=None, debug=None):
        # FMI passes a log message as a printf format string (fmi2CallbackLogger): a bare '%' in
        # it (a path, "95%") would be read as a conversion by the importer, or crash it.
        super().log(str(msg).replace("%", "%%"), status, category, debug)

    def exit_initialization_mode(self):
        try:
            config = config_from_parameters(self._values)
            model_file = str(self._values["model_file"]) or str(_DEFAULT_MODEL)
            try:
                model = TorqueModel.load(model_file)
            except TorqueModelFileError as exc:  # name the FMU parameter, like config_from_parameters
                raise TorqueModelFileError(f"parameter model_file: {exc}") from exc
            supervisor = supervisor_from_parameters(self._values)
            with _forwarded_to_fmu_log(self):  # e.g. a horizon compiled on its first use: say so
                self._controller = MpcController(config, model, supervisor=supervisor)
        except (ControllerError, ValueError, ImportError) as exc:  # ImportError: a backend's package missing
            self._rejected = f"TendonMpc initialization rejected: {exc}"
            reject_initialization(self, self._rejected)  # the call fails (fmi2Error): see plant_models.fmi_failure
        # Until the first step the command holds the measured position (inside the bounds; 0 under a
        # Jacobi master, which sets no input before the first step), flagged as no command
        # (cmd_valid false): the robot holds wherever it stands.
        bounds = self._controller.bounds
        held = self._in[:N_MOTORS] if np.all(np.isfinite(self._in[:N_MOTORS])) else np.zeros(N_MOTORS)
        self._out[_CMD] = np.clip(held, bounds.theta_min, bounds.theta_max)
        self._out[_PLAN_THETA] = np.tile(self._out[_CMD], PLAN_POINTS - 1)
        self._out[_INDEX["brake_decel"]] = self._controller.brake_decel
        self._write_reference(0.0)
        self._out[_INDEX["p_ref_meas_x"]:_INDEX["p_ref_meas_x"] + 3] = self._out[_INDEX["p_ref_x"]:_INDEX["p_ref_x"] + 3]

    def do_step(self, current_time, step_size):
        refusal = refuse_step(ready=self._controller is not None, reason=self._rejected, current_time=current_time,
                              step_size=step_size, step_name="the controller's fixed step")
        if refusal is not None:
            return refused_step(self, refusal)  # a no-op step is taken; others fail (fmi2Error)
        k = int(round(current_time / step_size))
        r = self._controller.step(self._in[:N_MOTORS], self._in[N_MOTORS:2 * N_MOTORS],
                                  state_valid=self._values["state_valid"],
                                  tau_meas=self._in[_TAU],
                                  applied_step=self._values["applied_step"],
                                  applied_point=self._values["applied_point"], step_index=k)
        o, c, values = self._out, r.command, self._values
        values["cmd_valid"] = r.command_valid
        if r.command_valid:  # otherwise the held outputs stay (the robot ignores them anyway)
            o[_CMD] = c.theta_rad
            o[_INDEX["theta_dot_cmd_R"]:_INDEX["theta_dot_cmd_R"] + N_MOTORS] = c.theta_dot_rad_s
            o[_INDEX["theta_ddot_cmd_R"]:_INDEX["theta_ddot_cmd_R"] + N_MOTORS] = c.theta_ddot_rad_s2
            o[_PLAN_THETA] = r.stream_theta_rad[1:].ravel()
            o[_PLAN_THETA_DOT] = r.stream_theta_dot_rad_s[1:].ravel()
        o[_INDEX["tau_pred_R"]:_INDEX["tau_pred_R"] + len(r.tau_pred_mnm)] = r.tau_pred_mnm
        o[_INDEX["s"]] = r.s0
        o[_INDEX["slack_max"]] = r.slack_max_mnm
        o[_INDEX["lin_err_max"]] = r.lin_err_max_mnm
        o[_INDEX["solve_time"]] = 1e3 * r.timings.total_s
        o[_INDEX["qp_time"]] = 1e3 * r.timings.solver_s
        self._write_reference(r.xi)
        path = self._controller.config.path
        self._out[_INDEX["p_ref_meas_x"]:_INDEX["p_ref_meas_x"] + 3] = path.point(r.xi_measured)
        values["cmd_step"] = r.cmd_step
        values["status"] = int(r.status)
        if r.fault and not values["fault"]:  # once: the fault is latched
            self.log(f"supervised stop: {r.fault_reason}", Fmi2Status.warning)
        values["fault"] = r.fault
        values["fault_reason"] = r.fault_reason
        values["halted"] = r.halted
        values["iterations"] = int(r.iterations)
        if r.status >= r.status.FALLBACK_SHIFTED and r.command_valid:
            values["fallback_count"] += 1
        return True

    def _write_reference(self, xi: float) -> None:
        self._out[_INDEX["xi"]] = xi
        self._out[_INDEX["p_ref_x"]:_INDEX["p_ref_x"] + 3] = self._controller.config.path.point(xi)
