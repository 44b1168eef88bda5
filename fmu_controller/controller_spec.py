"""The controller FMU's variables (``TendonMpc.fmu``): one list drives the wrapper and the build.

Inputs carry the plant-slot output names (``theta_R``, ``theta_dot_R``, ``tau_R`` ...) and the
command outputs carry the plant-slot input names (``theta_cmd_R``, ``theta_dot_cmd_R`` ...), so a
system wires the loop with two shorthand connections ``["plant.*", "controller.*"]`` and
``["controller.*", "plant.*"]``.

Output timing: the outputs set by ``doStep(t_k, dt)`` describe the command for [t_k, t_k+1]:
``theta_cmd_*`` is the planned position at t_k+1 (the robot accepts desired positions), ``xi`` is
the path parameter xi_k+1 that the command aims at and ``p_ref_*`` is P_d(xi_k+1), so a logged row
at t_k+1 pairs the plant's measured state with the point it was sent toward.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

from fmu_controller.config_checks import FINITE, field_check
from fmu_controller.errors import MpcConfigError
from fmu_controller.mpc_config import MpcConfig
from fmu_controller.supervisor import SupervisorConfig
from plant_models.contract import (APPLIED_POINT, APPLIED_STEP, CMD_STEP, CMD_VALID, PLAN_POINTS, PLANT_INPUTS,
                                   PLANT_OUTPUTS, STATE_VALID, plan_signals, plan_theta_name)
from plant_models.model_structure import CONSTANT, Dependencies
from plant_models.params import MOTOR_NAMES, TORQUE_NAMES
from plant_models.paths.spec import PATH_PARAMETERS
from plant_models.variable_spec import VariableSpec, as_input, as_output, names, of_type, output_var, reals


def _outputs() -> list[VariableSpec]:
    out = [output_var(f"theta_cmd_{m}", "rad", f"commanded motor position (planned for the end of the step), motor {m}")
           for m in MOTOR_NAMES]
    out += [output_var(f"theta_dot_cmd_{m}", "rad/s", f"planned motor velocity at the end of the step, motor {m}")
            for m in MOTOR_NAMES]
    out += plan_signals("output")
    out += [output_var("brake_decel", "rad/s2", "deceleration every planned state can stop at inside the position "
                                                "bounds: the robot brakes with it when the streamed plan runs out")]
    out += [output_var(f"theta_ddot_cmd_{m}", "rad/s2", f"planned acceleration over the step, motor {m}")
            for m in MOTOR_NAMES]
    out += [output_var(f"tau_pred_{m}", "mN.m", f"linearized network torque planned for the end of the step, motor {m}")
            for m in TORQUE_NAMES]
    out += [output_var(f"p_ref_{a}", "m", f"desired tip position P_d(xi) the command aims at, {a}") for a in "xyz"]
    out += [output_var(f"p_ref_meas_{a}", "m",
                       f"P_d at the path parameter of the plan point this step's measured state answers (the plant "
                       f"slot's echo; lock-step: the previous p_ref): the reference the measurement is judged "
                       f"against, {a}") for a in "xyz"]
    out += [
        output_var("s", "1", "path-speed scaling factor s_0 applied"),
        output_var("xi", "1", "path parameter after this step, 0..1"),
        output_var("slack_max", "mN.m", "largest torque-bound slack of the plan"),
        output_var("lin_err_max", "mN.m", "largest |linearized - network torque| along the plan"),
        output_var("solve_time", "ms", "wall time of this step's solve"),
        output_var("qp_time", "ms", "wall time in the QP solver"),
    ]
    return out


#: Real inputs: the plant slot's measured outputs.
CONTROLLER_INPUTS: tuple[VariableSpec, ...] = tuple(as_input(s, start=0.0) for s in reals(PLANT_OUTPUTS))
#: Real outputs: the command (the plant slot's inputs), then what the controller did.
CONTROLLER_OUTPUTS: tuple[VariableSpec, ...] = tuple(_outputs())
#: Boolean input: the plant slot's handshake. While false the controller has no measurement: it
#: brakes from its last command, or, before it has ever had a state, sends no command at all.
STATE_VALID_INPUT = as_input(STATE_VALID, start=True,
                             description=STATE_VALID.description + "; while false the controller does not plan "
                                                                   "from them")
#: Integer inputs: the plant slot's echo of the plan point it had applied (before any: step -1, point 0).
INTEGER_INPUTS: tuple[VariableSpec, ...] = (as_input(APPLIED_STEP, start=-1), as_input(APPLIED_POINT, start=0))
#: Boolean output: the command handshake (false until the controller has seen a valid state).
CMD_VALID_OUTPUT = as_output(CMD_VALID, description="true when theta_cmd_* and theta_dot_cmd_* are a command; false "
                                                    "until the first valid measured state (the robot then holds)")
#: String output: why the supervisor stopped the robot ("" while it has not).
FAULT_REASON_OUTPUT = output_var("fault_reason", None, type="String", start="",
                                 description="the supervisor's reason for the supervised stop, with the threshold's "
                                             "parameter and the time; empty while there is none")
#: Boolean output: the supervised stop has brought every commanded velocity to 0.
HALTED_OUTPUT = output_var("halted", None, type="Boolean",
                           description="true once the supervised stop has brought every commanded velocity to 0")
#: Integer outputs.
INTEGER_OUTPUTS: tuple[VariableSpec, ...] = (
    as_output(CMD_STEP, description="the step k this command belongs to (the plant slot echoes it as applied_step)"),
    output_var("status", None, "MpcStatus code of this step (0 = solved and inside bounds; see docs/pages/reference/fmus.md)",
               type="Integer"),
    output_var("fallback_count", None, "steps so far whose command came from a fallback", type="Integer"),
    output_var("iterations", None, "solver iterations of this step", type="Integer"),
    output_var("fault", None, "safety supervisor: 0 none, 1 tracking error, 2 motor gap, 3 torque, 4 echo age, "
                              "5 stale rate (latched; the controller then brakes to a stop)", type="Integer"),
)
#: What the wrapper's outputs hold before the first step computes them (the FMI default 0 otherwise).
OUTPUT_START_VALUES: dict[str, int | bool] = {CMD_STEP.name: -1, CMD_VALID.name: False, HALTED_OUTPUT.name: False}

# The command outputs must be exactly the plant slot's inputs, so the shorthand wiring holds.
assert names(CONTROLLER_OUTPUTS)[:len(reals(PLANT_INPUTS))] == names(reals(PLANT_INPUTS))
assert ({s.name for s in PLANT_INPUTS} - {s.name for s in CONTROLLER_OUTPUTS}
        == {CMD_VALID_OUTPUT.name, CMD_STEP.name})
assert CMD_STEP.name in names(INTEGER_OUTPUTS)
# The echo inputs are exactly the plant slot's Integer outputs.
assert names(INTEGER_INPUTS) == names(of_type(PLANT_OUTPUTS, "Integer"))


# --- what the outputs depend on ------------------------------------------------------------------

#: The inputs ``exitInitializationMode`` reads: the measured positions, held as the command until the
#: first step (all five together: a non-finite one makes the wrapper hold 0 on every motor).
HELD_INPUTS: tuple[str, ...] = tuple(f"theta_{m}" for m in MOTOR_NAMES)
#: The outputs it holds them on: the command's positions and every streamed plan point's.
HELD_OUTPUTS: tuple[str, ...] = (tuple(f"theta_cmd_{m}" for m in MOTOR_NAMES)
                                 + tuple(plan_theta_name(m, j) for j in range(1, PLAN_POINTS) for m in MOTOR_NAMES))
#: The outputs it computes from the parameters alone: the braking deceleration, the path's first point.
CONFIGURED_OUTPUTS: tuple[str, ...] = ("brake_decel",) + tuple(f"p_ref_{a}" for a in "xyz") + tuple(
    f"p_ref_meas_{a}" for a in "xyz")
assert names(CONTROLLER_INPUTS)[:len(HELD_INPUTS)] == list(HELD_INPUTS)  # the wrapper holds self._in[:5]
assert set(HELD_OUTPUTS + CONFIGURED_OUTPUTS) <= set(names(CONTROLLER_OUTPUTS))


def output_dependencies() -> dict[str, Dependencies]:
    """What every output depends on (see :mod:`plant_models.model_structure`).

    Within a step: no input (the outputs are the last ``doStep``'s answer). At initialization:
    :data:`HELD_OUTPUTS` on :data:`HELD_INPUTS` and every parameter, :data:`CONFIGURED_OUTPUTS` on
    every parameter (a rejected one leaves them unset), every other output on nothing (it keeps
    its start: 0, ``cmd_valid`` false, ``cmd_step`` -1, ``fault_reason`` empty).
    """
    parameters = tuple(p.name for p in PARAMETERS)
    outputs = [v.name for v in VARIABLES if v.causality == "output"]
    held, configured = set(HELD_OUTPUTS), set(CONFIGURED_OUTPUTS)
    return {name: (Dependencies(initial=HELD_INPUTS + parameters) if name in held
                   else Dependencies(initial=parameters) if name in configured else CONSTANT)
            for name in outputs}


# --- parameters -----------------------------------------------------------------------------------
#
# One row per FMU parameter: its name, unit and description, and the field of the core's
# configuration it sets. Its start value and FMI type are read from that field's default in
# MpcConfig (or SupervisorConfig): the core's defaults are the FMU's, written once.

#: MpcConfig fields whose None the FMU writes as 0 (an FMI Real has no None): "no budget".
_ZERO_IS_NONE: tuple[str, ...] = ("solve_time_budget_s",)
_FMI_TYPES: dict[type, str] = {float: "Real", int: "Integer", bool: "Integer", str: "String"}
#: An entry of a per-motor field (its own FMU parameter) must be finite; the field's checks follow.
ENTRY_CHECK = FINITE


def _parameter(config: type, name: str, unit: str, field: str | None, description: str, *,
               index: int | None = None, start: Any = None) -> VariableSpec:
    """The FMU parameter ``name`` that sets ``config.field`` (entry ``index`` of a per-motor field).

    Its start is the field's default (None of a :data:`_ZERO_IS_NONE` field: 0.0, True: 1), its
    type follows from the start; ``start`` is given only for a parameter with no field. Its check
    is the field's (:func:`~fmu_controller.config_checks.field_check`); an entry of a per-motor
    field is checked on its own to be finite (:data:`ENTRY_CHECK`).
    """
    if field is not None:
        start = {f.name: f.default for f in dataclasses.fields(config)}[field]
        if index is not None:
            start = start[index]
        if start is None and field in _ZERO_IS_NONE:
            start = 0.0
        if isinstance(start, bool):
            start = int(start)
    typ = _FMI_TYPES[type(start)]
    check = ENTRY_CHECK if index is not None else field_check(config, field) if field is not None else None
    return VariableSpec(name=name, causality="parameter", variability="fixed", type=typ,
                        unit=(unit if typ == "Real" else None), description=description, start=start, field=field,
                        index=index, check=check)


def _mpc(name: str, unit: str, field: str, description: str, **kw: Any) -> VariableSpec:
    return _parameter(MpcConfig, name, unit, field, description, **kw)


def _sup(name: str, unit: str, field: str, description: str) -> VariableSpec:
    return _parameter(SupervisorConfig, name, unit, field, description)


#: Parameters that set MpcConfig fields.
MPC_PARAMETERS: tuple[VariableSpec, ...] = (
    _mpc("tau_max", "mN.m", "tau_max_mnm",
         "torque bound, all six motors: -tau_max <= torque <= tau_max (2f), softened by slacks"),
    _mpc("theta_dot_max", "rad/s", "theta_dot_max_rad_s", "velocity bound, all motors (2d), hard"),
    _mpc("theta_ddot_max", "rad/s2", "theta_ddot_max_rad_s2", "acceleration bound, all motors (2e), hard"),
    *(_mpc(f"theta_max_{m}", "rad", "theta_max_rad",
           f"position bound of motor {m}: -theta_max <= theta <= theta_max (2c), hard", index=i)
      for i, m in enumerate(MOTOR_NAMES)),
    _mpc("T", "s", "path_period_s", "desired period of the path, eq. (4): xi advances by s*dt/T"),
    _mpc("s_ref", "1", "s_ref", "reference path-speed factor, 0..1"),
    # The path's rows are the path package's (the system loader reads a path by the same names).
    *(_mpc(p.name, p.unit, p.field, p.description, index=p.index) for p in PATH_PARAMETERS),
    _mpc("N", "", "horizon", "prediction horizon in steps"),
    _mpc("w_p", "1", "w_p", "position-error weight Wp (each axis, on metres)"),
    _mpc("w_s", "1", "w_s", "path-speed weight Ws"),
    _mpc("w_t", "1", "w_t", "torque weight Wt (each motor, on mN.m)"),
    _mpc("w_a", "1", "w_a", "acceleration weight Wa (each motor)"),
    _mpc("w_sigma", "1", "w_sigma", "slack weight W_sigma (each motor, on mN.m), > 0"),
    _mpc("weights", "", "weights",
         "weight preset: paper (the paper's weights, the defaults) or a preset of the FMU's weight_presets.toml; "
         "it sets the weights left at their defaults"),
    _mpc("posture_weight", "1", "posture_weight",
         "weight of the posture term that holds the two redundant directions"),
    _mpc("qp_backend", "", "backend", "QP solver of the real-time iteration (casadi conic plugin)"),
    _mpc("solver_mode", "", "solver_mode", "rti (one QP per step) or nlp (ipopt to convergence, the reference)"),
    _mpc("solve_time_budget", "s", "solve_time_budget_s",
         "a solve that takes longer is not used: the fallback commands instead (for real-time runs; 0: no budget)"),
    _mpc("velocity_anchor", "", "velocity_anchor",
         "plan: start each plan from the previous plan's velocity (the servo's lag stays out of the plan); "
         "measured: from the measured velocity"),
    _mpc("measurement_delay", "", "measurement_delay_steps",
         "-1: the loop's delay read every step from the plant slot's echo (applied_step, applied_point); "
         "0..5: a fixed delay in steps between the measured state and the moment a new command acts, for a "
         "plant slot that echoes nothing"),
)
#: The wrapper's own parameter: which torque model to load.
MODEL_FILE_PARAMETER = _parameter(MpcConfig, "model_file", "", None,
                                  "torque-model .npz; empty: the trained model shipped in the FMU", start="")
#: Parameters that set SupervisorConfig fields (the supervisor is configured apart from the optimizer).
SUPERVISOR_PARAMETERS: tuple[VariableSpec, ...] = (
    _sup("supervisor", "", "enabled", "safety supervisor: 1 on (a breach latches a braking stop, status 6), 0 off"),
    _sup("sup_tracking_error", "m", "tracking_error_m",
         "largest tip error per axis, |P(theta_meas) - P_d(xi of the applied plan point)|"),
    _sup("sup_motor_gap", "rad", "motor_gap_rad", "largest |theta_meas - theta of the applied plan point|, any motor"),
    _sup("sup_motion_share", "1", "motion_share",
         "largest share of a motor's planned motion over the last 20 fresh echoes (at least 0.2 rad of it) that "
         "may fail to arrive (a stalled motor)"),
    _sup("sup_torque_limit", "mN.m", "torque_limit_mnm",
         "measured |tau| above this for sup_torque_steps consecutive steps is a fault"),
    _sup("sup_torque_steps", "", "torque_steps", "consecutive steps over sup_torque_limit that make a torque fault"),
    _sup("sup_echo_age", "", "echo_age_steps",
         "most steps the echo (applied_step, applied_point) may stay unchanged"),
    _sup("sup_stale_rate", "1", "stale_rate", "largest share of the last 100 steps whose echo did not advance"),
)
#: Every parameter, in registration order.
PARAMETERS: tuple[VariableSpec, ...] = MPC_PARAMETERS + (MODEL_FILE_PARAMETER,) + SUPERVISOR_PARAMETERS


def default_parameters() -> dict[str, float | int | str]:
    """Every parameter's start value (name -> value): what an FMU whose parameters nobody set runs."""
    return {p.name: p.start for p in PARAMETERS}


def config_fields(values: Mapping[str, Any]) -> dict[str, Any]:
    """The MpcConfig keyword arguments for the FMU's parameter values (name -> value), unchecked."""
    fields: dict[str, Any] = {}
    vectors: dict[str, dict[int, Any]] = {}
    for p in MPC_PARAMETERS:
        if p.index is None:
            fields[p.field] = values[p.name]
        else:
            vectors.setdefault(p.field, {})[p.index] = values[p.name]
    for field, entries in vectors.items():
        fields[field] = tuple(entries[i] for i in sorted(entries))
    for field in _ZERO_IS_NONE:
        if fields[field] == 0:  # the FMU's "no budget"
            fields[field] = None
    return fields


def config_from_parameters(values: Mapping[str, Any]) -> MpcConfig:
    """MpcConfig from the FMU's parameter values (name -> value); raises MpcConfigError naming the FMU parameter."""
    for p in MPC_PARAMETERS:
        # MpcConfig reports a non-finite entry for the whole vector; name the motor's parameter here.
        bound = values[p.name]
        if p.index is not None and not p.check.accepts(bound):
            raise MpcConfigError(f"parameter {p.name}: expected {p.check.expected}, got {bound!r}", field=p.field,
                                 index=p.index)
    try:
        return MpcConfig(**config_fields(values))
    except MpcConfigError as exc:
        raise MpcConfigError(f"parameter {_parameter_of(MPC_PARAMETERS, exc)}: {exc}", field=exc.field,
                             index=exc.index) from exc


def supervisor_from_parameters(values: Mapping[str, Any]) -> SupervisorConfig:
    """SupervisorConfig from the FMU's parameter values; raises MpcConfigError naming the FMU parameter."""
    switch = values["supervisor"]
    if isinstance(switch, bool) or switch not in (0, 1):
        raise MpcConfigError(f"parameter supervisor: expected 1 (on) or 0 (off), got {switch!r}", field="enabled")
    fields = {p.field: values[p.name] for p in SUPERVISOR_PARAMETERS if p.field != "enabled"}
    try:
        return SupervisorConfig(enabled=switch == 1, **fields)
    except MpcConfigError as exc:
        raise MpcConfigError(f"parameter {_parameter_of(SUPERVISOR_PARAMETERS, exc)}: {exc}", field=exc.field,
                             index=exc.index) from exc


def _parameter_of(table: tuple[VariableSpec, ...], exc: MpcConfigError) -> str:
    """The FMU parameter behind a configuration error: the row of its field (and motor), looked up."""
    rows = [p for p in table if p.field == exc.field]
    exact = [p for p in rows if p.index == exc.index]
    if exact or rows:
        return ", ".join(p.name for p in (exact or rows))
    return str(exc.field)  # a field the FMU does not expose (cannot come from its parameters)


#: Every variable of TendonMpc.fmu, in registration order: the one table the wrapper registers and
#: the build writes the modelDescription from.
VARIABLES: tuple[VariableSpec, ...] = (CONTROLLER_INPUTS + CONTROLLER_OUTPUTS + (STATE_VALID_INPUT, CMD_VALID_OUTPUT)
                                       + INTEGER_INPUTS + (FAULT_REASON_OUTPUT, HALTED_OUTPUT) + INTEGER_OUTPUTS
                                       + PARAMETERS)

