"""The plant contract: the variables every implementation of the plant slot offers.

The plant FMU (``MicroIgesPlant.fmu``) and the hardware-in-the-loop adapter (``HilAdapter.fmu``)
both expose exactly these inputs and outputs (names, units, causality), so the controller cannot
tell them apart. The conformance tests run against both implementations (the master checks
only what every system gets: names, causality, types and units of each connection, at load).

Torques are in mN·m (the unit the paper's weights and the torque networks use); everything else
is SI.

Two Boolean handshakes guard the loop's first exchange. A master that steps every unit before it
has exchanged any value (fmpy.ssp's ``simulate_ssp`` starts every connection at 0.0, a Jacobi
scheme) would otherwise hand the controller a robot "at 0 rad" and the robot a command "go to
0 rad" — metres of tendon travel from where it really is. ``state_valid`` (plant → controller)
says the measured outputs are a real state; ``cmd_valid`` (controller → plant) says the command
is one. A false flag is what such a master delivers (0.0 reads as false): the robot holds the
last valid command (at start: where it stands) and the controller neither plans from the
measurement nor advances the path. Both start true, so a unit driven alone keeps working.

Plan streaming and the echo. A command is the first point of a plan: ``theta_cmd_*`` /
``theta_dot_cmd_*`` are the plan's state at the end of step ``cmd_step``, and
``plan_theta_<m>_<j>`` / ``plan_theta_dot_<m>_<j>`` (j = 1 .. PLAN_POINTS-1) its state at the end
of step ``cmd_step + j``. A robot on its own clock that gets no new command for a tick follows
the plan it has (and brakes to a stop when it runs out, see docs/hil-protocol.md); a simulated
plant stepped in lock-step with the controller always has a new command and uses point 0 only.
Every measured state says which plan point the robot had applied when it was taken:
``applied_step`` (the ``cmd_step`` of that plan, -1 before any) and ``applied_point`` (j; 0 when
the command itself was applied). The controller compensates the loop's delay from this echo, a
fact the robot reports, instead of from an assumed constant.
"""

from __future__ import annotations

from plant_models.params import JOINT_NAMES, MOTOR_NAMES, TORQUE_NAMES
from plant_models.variable_spec import VariableSpec, input_var, names, of_type, output_var, reals

__all__ = ["APPLIED_POINT", "APPLIED_STEP", "BRAKE_DECEL", "CMD_STEP", "CMD_VALID", "PLAN_POINTS", "PLANT_INPUTS",
           "PLANT_OUTPUTS", "PLANT_TRUTH_OUTPUTS", "STATE_VALID", "names", "of_type", "plan_signals",
           "plan_theta_dot_name", "plan_theta_name", "reals"]


_MOTOR_LABEL = {"R": "roll", "e1": "elbow 1 (pitch)", "e2": "elbow 2 (yaw)", "W": "wrist pitch",
                "j1": "jaw 1 (wrist yaw)", "j2": "jaw 2 (follows jaw 1)"}


#: Points of a streamed plan, the command itself included (the command is point 0): 170 ms, so a
#: robot bridges a master that stalls for 150 ms without braking (past the controller's 10-step
#: horizon the points coast at the plan's last velocity while that stays viable). 17 points keep
#: a COMMAND datagram (64 + 80 per point = 1424 bytes) inside one 1500-byte Ethernet frame.
PLAN_POINTS = 17


def plan_theta_name(motor: str, j: int) -> str:
    """Input name of the plan's position at the end of step cmd_step + j (j >= 1)."""
    return f"plan_theta_{motor}_{j}"


def plan_theta_dot_name(motor: str, j: int) -> str:
    """Input name of the plan's velocity at the end of step cmd_step + j (j >= 1)."""
    return f"plan_theta_dot_{motor}_{j}"


def _motor_inputs() -> list[VariableSpec]:
    out = [input_var(f"theta_cmd_{m}", "rad", f"desired motor position, {_MOTOR_LABEL[m]} motor")
           for m in MOTOR_NAMES]
    out += [input_var(f"theta_dot_cmd_{m}", "rad/s",
                      f"velocity feed-forward of the desired motion, {_MOTOR_LABEL[m]} motor") for m in MOTOR_NAMES]
    return out


def plan_signals(causality: str) -> list[VariableSpec]:
    """The plan beyond the command, point-major (every motor's position at j = 1, 2, ...; then the
    velocities): the plant slot's inputs, or (``causality="output"``) the controller's outputs."""
    make = {"input": input_var, "output": output_var}[causality]
    out = []
    for quantity, unit, name_of in (("position", "rad", plan_theta_name), ("velocity", "rad/s", plan_theta_dot_name)):
        for j in range(1, PLAN_POINTS):
            out += [make(name_of(m, j), unit, f"streamed plan: {quantity} at the end of step cmd_step + {j}, "
                                              f"{_MOTOR_LABEL[m]} motor")
                    for m in MOTOR_NAMES]
    return out


def _outputs() -> list[VariableSpec]:
    out = [output_var(f"theta_{m}", "rad", f"measured motor position, {_MOTOR_LABEL[m]} motor") for m in MOTOR_NAMES]
    out += [output_var(f"theta_dot_{m}", "rad/s", f"measured motor velocity, {_MOTOR_LABEL[m]} motor")
            for m in MOTOR_NAMES]
    out += [output_var(f"tau_{m}", "mN.m", f"measured motor torque, {_MOTOR_LABEL[m]} motor") for m in TORQUE_NAMES]
    return out


def _plant_truth() -> list[VariableSpec]:
    """Outputs a simulated plant knows and a real robot does not measure (joints, true tip)."""
    out = [output_var(f"q_{j}", "rad", f"true joint angle {j}") for j in JOINT_NAMES]
    out += [output_var(f"tip_{a}", "m", f"true tip position, {a} in the base frame") for a in "xyz"]
    return out


#: The command handshake (module docstring).
CMD_VALID = input_var("cmd_valid", None, type="Boolean", start=True,
                      description="true when theta_cmd_* and theta_dot_cmd_* carry a command; while false the "
                                  "motors hold the last valid command (at start: where they stand) with zero "
                                  "velocity feed-forward")
#: The measurement handshake (module docstring).
STATE_VALID = output_var("state_valid", None, type="Boolean",
                         description="true when theta_*, theta_dot_* and tau_* are a measured state of the robot")

#: The deceleration the robot brakes with when the streamed plan runs out.
BRAKE_DECEL = input_var("brake_decel", "rad/s2", start=10.0,
                        description="deceleration, every motor, a robot on its own clock brakes with when the streamed "
                                    "plan runs out (the controller's: every planned state can stop inside the position "
                                    "bounds at it); unused by a plant stepped in lock-step")
#: The step a command (and the plan it starts) belongs to.
CMD_STEP = input_var("cmd_step", None, type="Integer", start=-1,
                     description="the controller step k the command belongs to: theta_cmd_* is the plan's state at "
                                 "the end of step k, plan_*_j at the end of step k + j; -1: no step given (the "
                                 "plant slot uses its own step count)")
#: The echo: which plan point the robot had applied when the state was measured.
APPLIED_STEP = output_var("applied_step", None, type="Integer",
                          description="cmd_step of the plan whose point the robot had applied when this state was "
                                      "measured; -1 before the first command")
APPLIED_POINT = output_var("applied_point", None, type="Integer",
                           description="index j of that plan point (0: the command itself; j >= 1: the robot was "
                                       "following the streamed plan; j >= PLAN_POINTS: braking past its end)")

#: Inputs of the plant slot: commanded motion, the streamed plan, its step, then the handshake.
PLANT_INPUTS: tuple[VariableSpec, ...] = (tuple(_motor_inputs()) + tuple(plan_signals("input"))
                                   + (BRAKE_DECEL, CMD_STEP, CMD_VALID))
#: Outputs every plant-slot implementation offers: what the controller needs (Reals, the echo, the handshake).
PLANT_OUTPUTS: tuple[VariableSpec, ...] = tuple(_outputs()) + (APPLIED_STEP, APPLIED_POINT, STATE_VALID)
#: Outputs of the simulated plant beyond the contract (true state; HIL reports them as NaN-free
#: zeros only if the robot sends them, so the controller never depends on them).
PLANT_TRUTH_OUTPUTS: tuple[VariableSpec, ...] = tuple(_plant_truth())
