"""The plant contract: the variables every implementation of the plant slot offers.

The plant FMU (``MicroIgesPlant.fmu``) and the hardware-in-the-loop adapter (``HilAdapter.fmu``)
both expose exactly these inputs and outputs (names, units, causality), so the controller cannot
tell them apart. The master checks a plant slot against this list at load, and the conformance
tests run against both implementations.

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
    start: float | bool = 0.0
    type: str = "Real"  # "Real" or "Boolean"


_MOTOR_LABEL = {"R": "roll", "e1": "elbow 1 (pitch)", "e2": "elbow 2 (yaw)", "W": "wrist pitch",
                "j1": "jaw 1 (wrist yaw)", "j2": "jaw 2 (follows jaw 1)"}


def _motor_inputs() -> list[Signal]:
    out = [Signal(name=f"theta_cmd_{m}", causality="input", unit="rad",
                  description=f"desired motor position, {_MOTOR_LABEL[m]} motor") for m in MOTOR_NAMES]
    out += [Signal(name=f"theta_dot_cmd_{m}", causality="input", unit="rad/s",
                   description=f"velocity feed-forward of the desired motion, {_MOTOR_LABEL[m]} motor")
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

#: Inputs of the plant slot (commanded motion, then its handshake).
PLANT_INPUTS: tuple[Signal, ...] = tuple(_motor_inputs()) + (CMD_VALID,)
#: Outputs every plant-slot implementation offers: what the controller needs (Reals, then the handshake).
PLANT_OUTPUTS: tuple[Signal, ...] = tuple(_outputs()) + (STATE_VALID,)
#: Outputs of the simulated plant beyond the contract (true state; HIL reports them as NaN-free
#: zeros only if the robot sends them, so the controller never depends on them).
PLANT_TRUTH_OUTPUTS: tuple[Signal, ...] = tuple(_plant_truth())


def names(signals: tuple[Signal, ...]) -> list[str]:
    return [s.name for s in signals]


def reals(signals: tuple[Signal, ...]) -> tuple[Signal, ...]:
    """The Real signals of a list (the ones that travel as numbers, not as handshakes)."""
    return tuple(s for s in signals if s.type == "Real")
