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

import math
from dataclasses import dataclass
from typing import Any

from plant_models.contract import (APPLIED_POINT, APPLIED_STEP, CMD_STEP, CMD_VALID, PLAN_POINTS, PLANT_INPUTS,
                                   PLANT_OUTPUTS, STATE_VALID, Signal, names, of_type, plan_signals, plan_theta_name,
                                   reals)
from plant_models.model_structure import CONSTANT, Dependencies
from plant_models.params import MOTOR_NAMES, TORQUE_NAMES


def _inputs() -> list[Signal]:
    return [Signal(name=s.name, causality="input", unit=s.unit, description=s.description)
            for s in reals(PLANT_OUTPUTS)]


def _outputs() -> list[Signal]:
    out = [Signal(name=f"theta_cmd_{m}", causality="output", unit="rad",
                  description=f"commanded motor position (planned for the end of the step), motor {m}")
           for m in MOTOR_NAMES]
    out += [Signal(name=f"theta_dot_cmd_{m}", causality="output", unit="rad/s",
                   description=f"planned motor velocity at the end of the step, motor {m}") for m in MOTOR_NAMES]
    out += plan_signals("output")
    out += [Signal(name="brake_decel", causality="output", unit="rad/s2",
                   description="deceleration every planned state can stop at inside the position bounds: the "
                               "robot brakes with it when the streamed plan runs out")]
    out += [Signal(name=f"theta_ddot_cmd_{m}", causality="output", unit="rad/s2",
                   description=f"planned acceleration over the step, motor {m}") for m in MOTOR_NAMES]
    out += [Signal(name=f"tau_pred_{m}", causality="output", unit="mN.m",
                   description=f"linearized network torque planned for the end of the step, motor {m}")
            for m in TORQUE_NAMES]
    out += [Signal(name=f"p_ref_{a}", causality="output", unit="m",
                   description=f"desired tip position P_d(xi) the command aims at, {a}") for a in "xyz"]
    out += [Signal(name=f"p_ref_meas_{a}", causality="output", unit="m",
                   description=f"P_d at the path parameter of the plan point this step's measured state answers "
                               f"(the plant slot's echo; lock-step: the previous p_ref): the reference the "
                               f"measurement is judged against, {a}") for a in "xyz"]
    out += [
        Signal(name="s", causality="output", unit="1", description="path-speed scaling factor s_0 applied"),
        Signal(name="xi", causality="output", unit="1", description="path parameter after this step, 0..1"),
        Signal(name="slack_max", causality="output", unit="mN.m",
               description="largest torque-bound slack of the plan"),
        Signal(name="lin_err_max", causality="output", unit="mN.m",
               description="largest |linearized - network torque| along the plan"),
        Signal(name="solve_time", causality="output", unit="ms", description="wall time of this step's solve"),
        Signal(name="qp_time", causality="output", unit="ms", description="wall time in the QP solver"),
    ]
    return out


#: Integer outputs (variability discrete).
INTEGER_OUTPUTS: tuple[tuple[str, str], ...] = (
    (CMD_STEP.name, "the step k this command belongs to (the plant slot echoes it as applied_step)"),
    ("status", "MpcStatus code of this step (0 = solved and inside bounds; see README)"),
    ("fallback_count", "steps so far whose command came from a fallback"),
    ("iterations", "solver iterations of this step"),
    ("fault", "safety supervisor: 0 none, 1 tracking error, 2 motor gap, 3 torque, 4 echo age, 5 stale rate "
              "(latched; the controller then brakes to a stop)"),
)
#: Integer inputs: the plant slot's echo of the plan point it had applied.
INTEGER_INPUTS: tuple[Signal, ...] = tuple(Signal(name=s.name, causality="input", unit=None, type="Integer",
                                                  start=s.start, description=s.description)
                                           for s in (APPLIED_STEP, APPLIED_POINT))
#: String output: why the supervisor stopped the robot ("" while it has not).
FAULT_REASON_OUTPUT = Signal(name="fault_reason", causality="output", unit=None, type="String", start="",
                             description="the supervisor's reason for the supervised stop, with the threshold's "
                                         "parameter and the time; empty while there is none")
#: Boolean output: the supervised stop has brought every commanded velocity to 0.
HALTED_OUTPUT = Signal(name="halted", causality="output", unit=None, type="Boolean", start=False,
                       description="true once the supervised stop has brought every commanded velocity to 0")

#: Real inputs: the plant slot's measured outputs.
CONTROLLER_INPUTS: tuple[Signal, ...] = tuple(_inputs())
#: Real outputs: the command (the plant slot's inputs), then what the controller did.
CONTROLLER_OUTPUTS: tuple[Signal, ...] = tuple(_outputs())
#: Boolean input: the plant slot's handshake. While false the controller has no measurement: it
#: brakes from its last command, or, before it has ever had a state, sends no command at all.
STATE_VALID_INPUT = Signal(name=STATE_VALID.name, causality="input", unit=None, type="Boolean", start=True,
                           description=STATE_VALID.description + "; while false the controller does not "
                                       "plan from them")
#: Boolean output: the command handshake (false until the controller has seen a valid state).
CMD_VALID_OUTPUT = Signal(name=CMD_VALID.name, causality="output", unit=None, type="Boolean", start=False,
                          description="true when theta_cmd_* and theta_dot_cmd_* are a command; false until "
                                      "the first valid measured state (the robot then holds)")

# The command outputs must be exactly the plant slot's inputs, so the shorthand wiring holds.
assert names(CONTROLLER_OUTPUTS)[:len(reals(PLANT_INPUTS))] == names(reals(PLANT_INPUTS))
assert ({s.name for s in PLANT_INPUTS} - {s.name for s in CONTROLLER_OUTPUTS}
        == {CMD_VALID_OUTPUT.name, CMD_STEP.name})
assert CMD_STEP.name in {name for name, _ in INTEGER_OUTPUTS}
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
    outputs = (names(CONTROLLER_OUTPUTS) + [CMD_VALID_OUTPUT.name, FAULT_REASON_OUTPUT.name, HALTED_OUTPUT.name]
               + [name for name, _ in INTEGER_OUTPUTS])
    held, configured = set(HELD_OUTPUTS), set(CONFIGURED_OUTPUTS)
    return {name: (Dependencies(initial=HELD_INPUTS + parameters) if name in held
                   else Dependencies(initial=parameters) if name in configured else CONSTANT)
            for name in outputs}


# --- parameters -----------------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class FmuParameter:
    """A tunable parameter of the controller FMU (causality parameter, variability fixed).

    ``config_field``: the MpcConfig field it sets (None: handled by the wrapper, or by
    :func:`config_from_parameters` itself).
    """

    name: str
    type: str  # "Real", "Integer" or "String"
    unit: str  # "" for Integer/String
    description: str
    start: float | int | str
    config_field: str | None


def _parameters() -> list[FmuParameter]:
    from plant_models.params import THETA_MAX_RAD, PATH_ALPHA_F_RAD, PATH_RADIUS_M, PATH_Z_M

    out = [
        FmuParameter(name="tau_max", type="Real", unit="mN.m", start=1.0, config_field="tau_max_mnm",
                     description="torque bound, all six motors: -tau_max <= torque <= tau_max (2f), softened by slacks"),
        FmuParameter(name="theta_dot_max", type="Real", unit="rad/s", start=10.0, config_field="theta_dot_max_rad_s",
                     description="velocity bound, all motors (2d), hard"),
        FmuParameter(name="theta_ddot_max", type="Real", unit="rad/s2", start=10.0,
                     config_field="theta_ddot_max_rad_s2", description="acceleration bound, all motors (2e), hard"),
    ]
    out += [FmuParameter(name=f"theta_max_{m}", type="Real", unit="rad", start=b, config_field=None,
                         description=f"position bound of motor {m}: -theta_max <= theta <= theta_max (2c), hard")
            for m, b in zip(MOTOR_NAMES, THETA_MAX_RAD)]
    out += [
        FmuParameter(name="T", type="Real", unit="s", start=30.0, config_field="path_period_s",
                     description="desired period of the path, eq. (4): xi advances by s*dt/T"),
        FmuParameter(name="s_ref", type="Real", unit="1", start=1.0, config_field="s_ref",
                     description="reference path-speed factor, 0..1"),
        FmuParameter(name="path_radius", type="Real", unit="m", start=PATH_RADIUS_M, config_field="path_radius_m",
                     description="circle radius r of the path"),
        FmuParameter(name="path_z", type="Real", unit="m", start=PATH_Z_M, config_field="path_z_m",
                     description="constant height z of the path"),
        FmuParameter(name="alpha_f", type="Real", unit="rad", start=PATH_ALPHA_F_RAD, config_field="path_alpha_f_rad",
                     description="final path angle alpha_f (4*pi: two loops)"),
        FmuParameter(name="N", type="Integer", unit="", start=10, config_field="horizon",
                     description="prediction horizon in steps"),
        FmuParameter(name="w_p", type="Real", unit="1", start=1e8, config_field="w_p",
                     description="position-error weight Wp (each axis, on metres)"),
        FmuParameter(name="w_s", type="Real", unit="1", start=10.0, config_field="w_s",
                     description="path-speed weight Ws"),
        FmuParameter(name="w_t", type="Real", unit="1", start=1e2, config_field="w_t",
                     description="torque weight Wt (each motor, on mN.m)"),
        FmuParameter(name="w_a", type="Real", unit="1", start=1e-2, config_field="w_a",
                     description="acceleration weight Wa (each motor)"),
        FmuParameter(name="w_sigma", type="Real", unit="1", start=1e6, config_field="w_sigma",
                     description="slack weight W_sigma (each motor, on mN.m), > 0"),
        FmuParameter(name="posture_weight", type="Real", unit="1", start=1e4, config_field="posture_weight",
                     description="weight of the posture term that holds the two redundant directions"),
        FmuParameter(name="qp_backend", type="String", unit="", start="daqp", config_field="backend",
                     description="QP solver of the real-time iteration (casadi conic plugin)"),
        FmuParameter(name="solver_mode", type="String", unit="", start="rti", config_field="solver_mode",
                     description="rti (one QP per step) or nlp (ipopt to convergence, the reference)"),
        FmuParameter(name="solve_time_budget", type="Real", unit="s", start=0.0, config_field="solve_time_budget_s",
                     description="a solve that takes longer is not used: the fallback commands instead "
                                 "(for real-time runs; 0: no budget)"),
        FmuParameter(name="velocity_anchor", type="String", unit="", start="plan", config_field="velocity_anchor",
                     description="plan: start each plan from the previous plan's velocity (the servo's lag "
                                 "stays out of the plan); measured: from the measured velocity"),
        FmuParameter(name="measurement_delay", type="Integer", unit="", start=-1,
                     config_field="measurement_delay_steps",
                     description="-1: the loop's delay read every step from the plant slot's echo (applied_step, "
                                 "applied_point); 0..5: a fixed delay in steps between the measured state and the "
                                 "moment a new command acts, for a plant slot that echoes nothing"),
        FmuParameter(name="model_file", type="String", unit="", start="", config_field=None,
                     description="torque-model .npz; empty: the trained model shipped in the FMU"),
    ]
    out += _supervisor_parameters()
    return out


#: FMU parameter -> SupervisorConfig field (the supervisor is configured apart from the optimizer).
SUPERVISOR_FIELDS: dict[str, str] = {
    "supervisor": "enabled", "sup_tracking_error": "tracking_error_m", "sup_motor_gap": "motor_gap_rad",
    "sup_motion_share": "motion_share", "sup_torque_limit": "torque_limit_mnm", "sup_torque_steps": "torque_steps",
    "sup_echo_age": "echo_age_steps", "sup_stale_rate": "stale_rate",
}


def _supervisor_parameters() -> list[FmuParameter]:
    from fmu_controller.supervisor import SupervisorConfig

    d = SupervisorConfig()
    return [
        FmuParameter(name="supervisor", type="Integer", unit="", start=1, config_field=None,
                     description="safety supervisor: 1 on (a breach latches a braking stop, status 6), 0 off"),
        FmuParameter(name="sup_tracking_error", type="Real", unit="m", start=d.tracking_error_m, config_field=None,
                     description="largest tip error per axis, |P(theta_meas) - P_d(xi of the applied plan point)|"),
        FmuParameter(name="sup_motor_gap", type="Real", unit="rad", start=d.motor_gap_rad, config_field=None,
                     description="largest |theta_meas - theta of the applied plan point|, any motor"),
        FmuParameter(name="sup_motion_share", type="Real", unit="1", start=d.motion_share, config_field=None,
                     description="largest share of a motor's planned motion over the last 20 fresh echoes (at least "
                                 "0.2 rad of it) that may fail to arrive (a stalled motor)"),
        FmuParameter(name="sup_torque_limit", type="Real", unit="mN.m", start=d.torque_limit_mnm, config_field=None,
                     description="measured |tau| above this for sup_torque_steps consecutive steps is a fault"),
        FmuParameter(name="sup_torque_steps", type="Integer", unit="", start=d.torque_steps, config_field=None,
                     description="consecutive steps over sup_torque_limit that make a torque fault"),
        FmuParameter(name="sup_echo_age", type="Integer", unit="", start=d.echo_age_steps, config_field=None,
                     description="most steps the echo (applied_step, applied_point) may stay unchanged"),
        FmuParameter(name="sup_stale_rate", type="Real", unit="1", start=d.stale_rate, config_field=None,
                     description="largest share of the last 100 steps whose echo did not advance"),
    ]


PARAMETERS: tuple[FmuParameter, ...] = tuple(_parameters())


def config_from_parameters(values: dict[str, Any]) -> Any:
    """MpcConfig from the FMU's parameter values (name -> value); raises MpcConfigError naming the FMU parameter."""
    from fmu_controller.errors import MpcConfigError
    from fmu_controller.mpc_config import MpcConfig

    fields: dict[str, Any] = {}
    for p in PARAMETERS:
        if p.config_field is not None:
            fields[p.config_field] = values[p.name]
    fields["theta_max_rad"] = tuple(values[f"theta_max_{m}"] for m in MOTOR_NAMES)
    if fields["solve_time_budget_s"] == 0:  # the FMU's "no budget"
        fields["solve_time_budget_s"] = None
    for m, bound in zip(MOTOR_NAMES, fields["theta_max_rad"]):
        # MpcConfig reports a non-finite entry for the whole vector; name the motor's parameter here.
        if not (isinstance(bound, (int, float)) and math.isfinite(bound)):
            raise MpcConfigError(f"parameter theta_max_{m}: expected a finite number, got {bound!r}")
    try:
        return MpcConfig(**fields)
    except MpcConfigError as exc:
        raise MpcConfigError(f"parameter {_fmu_parameter_of(str(exc))}: {exc}") from exc


def supervisor_from_parameters(values: dict[str, Any]) -> Any:
    """SupervisorConfig from the FMU's parameter values; raises MpcConfigError naming the FMU parameter."""
    from fmu_controller.errors import MpcConfigError
    from fmu_controller.supervisor import SupervisorConfig

    switch = values["supervisor"]
    if isinstance(switch, bool) or switch not in (0, 1):
        raise MpcConfigError(f"parameter supervisor: expected 1 (on) or 0 (off), got {switch!r}")
    fields = {field: values[name] for name, field in SUPERVISOR_FIELDS.items() if name != "supervisor"}
    try:
        return SupervisorConfig(enabled=switch == 1, **fields)
    except MpcConfigError as exc:
        field = str(exc).split(":", 1)[0]
        name = next((n for n, f in SUPERVISOR_FIELDS.items() if f == field), field)
        raise MpcConfigError(f"parameter {name}: {exc}") from exc


def _fmu_parameter_of(message: str) -> str:
    """The FMU parameter behind an MpcConfigError message ``"<field>[<i>]: ..."``."""
    field, _, index = message.split(":", 1)[0].partition("[")
    if field in ("theta_max_rad", "theta_min_rad"):
        return f"theta_max_{MOTOR_NAMES[int(index.rstrip(']'))]}" if index else "theta_max_*"
    for p in PARAMETERS:  # exact names first: "w_sigma" also starts with "w_s"
        if p.config_field == field:
            return p.name
    for p in PARAMETERS:
        if p.config_field is not None and field.startswith(p.config_field.rsplit("_max", 1)[0]):
            return p.name
    return field


def variable_units() -> dict[str, str]:
    """Unit of every Real variable of TendonMpc.fmu (for the build's modelDescription post-processing)."""
    units = {s.name: s.unit for s in CONTROLLER_INPUTS + CONTROLLER_OUTPUTS}
    units.update({p.name: p.unit for p in PARAMETERS if p.type == "Real"})
    return units
