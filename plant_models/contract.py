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

from dataclasses import dataclass

from plant_models.params import JOINT_NAMES, MOTOR_NAMES, TORQUE_NAMES


@dataclass(frozen=True, kw_only=True)
class Signal:
    """One scalar FMU variable of the contract."""

    name: str
    causality: str  # "input" or "output"
    unit: str | None  # FMI unit name (declared in the modelDescription's UnitDefinitions); None: Boolean
    description: str
    start: float | int | bool = 0.0
    type: str = "Real"  # "Real", "Integer" or "Boolean"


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


def _motor_inputs() -> list[Signal]:
    out = [Signal(name=f"theta_cmd_{m}", causality="input", unit="rad",
                  description=f"desired motor position, {_MOTOR_LABEL[m]} motor") for m in MOTOR_NAMES]
    out += [Signal(name=f"theta_dot_cmd_{m}", causality="input", unit="rad/s",
                   description=f"velocity feed-forward of the desired motion, {_MOTOR_LABEL[m]} motor")
            for m in MOTOR_NAMES]
    return out


def plan_signals(causality: str) -> list[Signal]:
    """The plan beyond the command, point-major (every motor's position at j = 1, 2, ...; then the
    velocities): the plant slot's inputs, or (``causality="output"``) the controller's outputs."""
    out = []
    for quantity, unit, name_of in (("position", "rad", plan_theta_name), ("velocity", "rad/s", plan_theta_dot_name)):
        for j in range(1, PLAN_POINTS):
            out += [Signal(name=name_of(m, j), causality=causality, unit=unit,
                           description=f"streamed plan: {quantity} at the end of step cmd_step + {j}, "
                                       f"{_MOTOR_LABEL[m]} motor")
                    for m in MOTOR_NAMES]
    return out


def _outputs() -> list[Signal]:
    out = [Signal(name=f"theta_{m}", causality="output", unit="rad",
                  description=f"measured motor position, {_MOTOR_LABEL[m]} motor") for m in MOTOR_NAMES]
    out += [Signal(name=f"theta_dot_{m}", causality="output", unit="rad/s",
                   description=f"measured motor velocity, {_MOTOR_LABEL[m]} motor") for m in MOTOR_NAMES]
    out += [Signal(name=f"tau_{m}", causality="output", unit="mN.m",
                   description=f"measured motor torque, {_MOTOR_LABEL[m]} motor") for m in TORQUE_NAMES]
    return out


def _plant_truth() -> list[Signal]:
    """Outputs a simulated plant knows and a real robot does not measure (joints, true tip)."""
    out = [Signal(name=f"q_{j}", causality="output", unit="rad", description=f"true joint angle {j}")
           for j in JOINT_NAMES]
    out += [Signal(name=f"tip_{a}", causality="output", unit="m",
                   description=f"true tip position, {a} in the base frame") for a in "xyz"]
    return out


#: The command handshake (module docstring).
CMD_VALID = Signal(name="cmd_valid", causality="input", unit=None, type="Boolean", start=True,
                   description="true when theta_cmd_* and theta_dot_cmd_* carry a command; while false the "
                               "motors hold the last valid command (at start: where they stand) with zero "
                               "velocity feed-forward")
#: The measurement handshake (module docstring).
STATE_VALID = Signal(name="state_valid", causality="output", unit=None, type="Boolean", start=True,
                     description="true when theta_*, theta_dot_* and tau_* are a measured state of the robot")

#: The deceleration the robot brakes with when the streamed plan runs out.
BRAKE_DECEL = Signal(name="brake_decel", causality="input", unit="rad/s2", start=10.0,
                     description="deceleration, every motor, a robot on its own clock brakes with when the streamed "
                                 "plan runs out (the controller's: every planned state can stop inside the position "
                                 "bounds at it); unused by a plant stepped in lock-step")
#: The step a command (and the plan it starts) belongs to.
CMD_STEP = Signal(name="cmd_step", causality="input", unit=None, type="Integer", start=-1,
                  description="the controller step k the command belongs to: theta_cmd_* is the plan's state at "
                              "the end of step k, plan_*_j at the end of step k + j; -1: no step given (the "
                              "plant slot uses its own step count)")
#: The echo: which plan point the robot had applied when the state was measured.
APPLIED_STEP = Signal(name="applied_step", causality="output", unit=None, type="Integer", start=-1,
                      description="cmd_step of the plan whose point the robot had applied when this state was "
                                  "measured; -1 before the first command")
APPLIED_POINT = Signal(name="applied_point", causality="output", unit=None, type="Integer", start=0,
                       description="index j of that plan point (0: the command itself; j >= 1: the robot was "
                                   "following the streamed plan; j >= PLAN_POINTS: braking past its end)")

#: Inputs of the plant slot: commanded motion, the streamed plan, its step, then the handshake.
PLANT_INPUTS: tuple[Signal, ...] = (tuple(_motor_inputs()) + tuple(plan_signals("input"))
                                   + (BRAKE_DECEL, CMD_STEP, CMD_VALID))
#: Outputs every plant-slot implementation offers: what the controller needs (Reals, the echo, the handshake).
PLANT_OUTPUTS: tuple[Signal, ...] = tuple(_outputs()) + (APPLIED_STEP, APPLIED_POINT, STATE_VALID)
#: Outputs of the simulated plant beyond the contract (true state; HIL reports them as NaN-free
#: zeros only if the robot sends them, so the controller never depends on them).
PLANT_TRUTH_OUTPUTS: tuple[Signal, ...] = tuple(_plant_truth())


def names(signals: tuple[Signal, ...]) -> list[str]:
    return [s.name for s in signals]


def reals(signals: tuple[Signal, ...]) -> tuple[Signal, ...]:
    """The Real signals of a list (the ones that travel as numbers, not as handshakes)."""
    return tuple(s for s in signals if s.type == "Real")


def of_type(signals: tuple[Signal, ...], typ: str) -> tuple[Signal, ...]:
    """The signals of one FMI type ("Real", "Integer" or "Boolean")."""
    return tuple(s for s in signals if s.type == typ)
