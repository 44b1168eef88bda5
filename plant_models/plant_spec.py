"""The plant FMU's variable list (``MicroIgesPlant.fmu``): one record per FMI variable.

Built from the plant contract (:mod:`plant_models.contract`: the inputs and outputs every
plant-slot implementation offers, and the simulated plant's truth outputs), plus two command-fault
counters and the parameters a user would tune (defaults from
:class:`~plant_models.plant_params.PlantParams`). The FMU wrapper registers exactly these
variables, in this order. ``cosim.packaging.fmu_build`` reads their units from :data:`VARIABLES`.
:func:`plant_from_parameters` turns the FMU's parameter values into a plant.

Real outputs follow the plant's output vector (:data:`plant_models.transmission.OUTPUT_LAYOUT`);
this module checks that at import.
"""

from __future__ import annotations

import math
from typing import Callable, Mapping

from plant_models.contract import (APPLIED_POINT, APPLIED_STEP, BRAKE_DECEL, CMD_STEP, CMD_VALID, PLAN_POINTS, PLANT_INPUTS,
                                   PLANT_OUTPUTS, PLANT_TRUTH_OUTPUTS, of_type, plan_theta_dot_name,
                                   plan_theta_name, reals)
from plant_models.model_structure import CONSTANT, Dependencies
from plant_models.params import MOTOR_NAMES, STEP_S, THETA_MAX_RAD
from plant_models.plant_params import PlantConfigError, PlantParams
from plant_models.transmission import N_OUTPUTS, OUTPUT_LAYOUT, TendonPlant
from plant_models.variable_spec import VariableSpec  # VariableSpec: also plant_spec.VariableSpec

_DEFAULTS = PlantParams()
_SCALE_DESCRIPTIONS = {
    "tau_noise_scale": "multiplies the torque-sensor noise std (default std = the paper's Table I test "
                       "RMSE per motor); 0 gives noise-free torques",
    "friction_scale": "multiplies every friction term (motor viscous and Coulomb, capstan friction)",
    "backlash_scale": "multiplies every tendon backlash gap; 0 gives backlash-free tendons",
    "stiffness_scale": "multiplies the flexible section's joint stiffness (the posture-dependent "
                       "elastic-return torque)",
}

#: Inputs: the contract's commanded motion and its handshake ``cmd_valid``.
INPUTS: tuple[VariableSpec, ...] = PLANT_INPUTS
#: Real outputs: the contract's Real outputs, then the simulated plant's truth (joint angles, tip).
REAL_OUTPUTS: tuple[VariableSpec, ...] = reals(PLANT_OUTPUTS) + PLANT_TRUTH_OUTPUTS
#: Integer outputs of the contract: the echo ``applied_step``, ``applied_point``.
ECHO_OUTPUTS: tuple[VariableSpec, ...] = of_type(PLANT_OUTPUTS, "Integer")
#: Boolean outputs: the contract's handshake ``state_valid``.
FLAG_OUTPUTS: tuple[VariableSpec, ...] = of_type(PLANT_OUTPUTS, "Boolean")
#: Integer outputs: how many command steps the plant rejected or clamped so far.
COUNTER_OUTPUTS: tuple[VariableSpec, ...] = (
    VariableSpec(name="rejected_commands", causality="output", variability="discrete", type="Integer",
                 unit=None, start=None,
                 description="steps whose command had a non-finite entry; the motors held the last "
                             "valid position with zero velocity feed-forward"),
    VariableSpec(name="clamped_commands", causality="output", variability="discrete", type="Integer",
                 unit=None, start=None,
                 description="steps whose command had a position outside the motor bounds or a velocity "
                             "feed-forward beyond the servo's limit; clamped"),
)
#: Parameters: the seed, the four scale factors, and the initial motor positions.
PARAMETERS: tuple[VariableSpec, ...] = (
    (VariableSpec(name="noise_seed", causality="parameter", variability="fixed", type="Integer", unit=None,
                  start=_DEFAULTS.noise_seed,
                  description="seed of the torque-sensor noise: the same seed gives the same noise"),)
    + tuple(VariableSpec(name=name, causality="parameter", variability="fixed", type="Real", unit="1",
                         start=float(getattr(_DEFAULTS, name)), description=text)
            for name, text in _SCALE_DESCRIPTIONS.items())
    + tuple(VariableSpec(name=f"theta0_{m}", causality="parameter", variability="fixed", type="Real", unit="rad",
                         start=0.0,
                         description=f"initial position of motor {m}; the plant starts at rest there, the "
                                     f"tendons already carrying the elastic load")
            for m in MOTOR_NAMES)
)
#: Every variable, in registration order.
VARIABLES: tuple[VariableSpec, ...] = INPUTS + REAL_OUTPUTS + ECHO_OUTPUTS + FLAG_OUTPUTS + COUNTER_OUTPUTS + PARAMETERS

THETA_CMD_NAMES: tuple[str, ...] = tuple(f"theta_cmd_{m}" for m in MOTOR_NAMES)
THETA_DOT_CMD_NAMES: tuple[str, ...] = tuple(f"theta_dot_cmd_{m}" for m in MOTOR_NAMES)
#: The streamed plan beyond the command: PLAN_THETA_NAMES[j-1] are the 5 positions of point j.
PLAN_THETA_NAMES: tuple[tuple[str, ...], ...] = tuple(tuple(plan_theta_name(m, j) for m in MOTOR_NAMES)
                                                      for j in range(1, PLAN_POINTS))
PLAN_THETA_DOT_NAMES: tuple[tuple[str, ...], ...] = tuple(tuple(plan_theta_dot_name(m, j) for m in MOTOR_NAMES)
                                                          for j in range(1, PLAN_POINTS))
BRAKE_DECEL_NAME: str = BRAKE_DECEL.name
CMD_STEP_NAME: str = CMD_STEP.name
APPLIED_STEP_NAME: str = APPLIED_STEP.name
APPLIED_POINT_NAME: str = APPLIED_POINT.name
REAL_OUTPUT_NAMES: tuple[str, ...] = tuple(v.name for v in REAL_OUTPUTS)
CMD_VALID_NAME: str = CMD_VALID.name
COUNTER_NAMES: tuple[str, ...] = tuple(v.name for v in COUNTER_OUTPUTS)
PARAMETER_NAMES: tuple[str, ...] = tuple(v.name for v in PARAMETERS)


def _check_layout() -> None:
    """The Real outputs must be the plant's output vector, entry by entry, in the same order."""
    expected = [v.name for v in INPUTS if v.type == "Real"]
    plan = tuple(n for point in PLAN_THETA_NAMES for n in point) + tuple(n for point in PLAN_THETA_DOT_NAMES
                                                                         for n in point)
    if tuple(expected) != THETA_CMD_NAMES + THETA_DOT_CMD_NAMES + plan + (BRAKE_DECEL_NAME,):
        raise RuntimeError(f"plant contract inputs {expected} are not theta_cmd_*, theta_dot_cmd_*, plan_* in "
                           f"motor order, then brake_decel")
    groups = {"theta": "theta_", "theta_dot": "theta_dot_", "tau_mnm": "tau_", "q": "q_", "tip": "tip_"}
    if len(REAL_OUTPUT_NAMES) != N_OUTPUTS:
        raise RuntimeError(f"plant spec has {len(REAL_OUTPUT_NAMES)} Real outputs, the plant {N_OUTPUTS}")
    for key, where in OUTPUT_LAYOUT.items():
        names = REAL_OUTPUT_NAMES[where]
        if not all(n.startswith(groups[key]) for n in names):
            raise RuntimeError(f"plant spec outputs {names} do not match the plant's {key!r} block")


_check_layout()



#: Outputs the plant's initialization leaves at their start: nothing applied yet (-1, point 0).
_CONSTANT_AT_START = (APPLIED_STEP.name, APPLIED_POINT.name)


def output_dependencies(variables: tuple[VariableSpec, ...] = VARIABLES) -> dict[str, Dependencies]:
    """What every output of ``variables`` depends on (see :mod:`plant_models.model_structure`).

    No output feeds through from an input. At initialization the plant reads only its
    parameters (``plant_from_parameters``), no input: every output it publishes then depends on
    every parameter, the echo it leaves at its start on nothing.
    """
    parameters = tuple(v.name for v in variables if v.causality == "parameter")
    return {v.name: CONSTANT if v.name in _CONSTANT_AT_START else Dependencies(initial=parameters)
            for v in variables if v.causality == "output"}


def start_values(variables: tuple[VariableSpec, ...] = VARIABLES) -> dict[str, float | int | bool | str]:
    """Initial value of every variable: start values for inputs and parameters, 0 (false) for outputs."""
    zero = {"Integer": 0, "Boolean": False}
    return {v.name: (v.start if v.start is not None else zero.get(v.type, 0.0)) for v in variables}


def plant_from_parameters(values: Mapping[str, float | int], *,
                          warn: Callable[[str], None] | None = None, step_s: float | None = None) -> TendonPlant:
    """The plant for the FMU parameters in ``values`` (other keys are ignored), stepped every
    ``step_s`` (default the FMU's fixed 10 ms).

    Raises :class:`~plant_models.plant_params.PlantConfigError` naming the parameter, its value
    and what is expected: a non-integer seed, a negative scale, an initial position outside
    the motor bounds, ...
    """
    seed = values.get("noise_seed", _DEFAULTS.noise_seed)
    if isinstance(seed, float) and seed.is_integer():
        seed = int(seed)
    scales = {name: float(values.get(name, getattr(_DEFAULTS, name))) for name in _SCALE_DESCRIPTIONS}
    params = PlantParams(noise_seed=seed, **scales)
    theta0 = []
    for motor, bound in zip(MOTOR_NAMES, THETA_MAX_RAD):
        name = f"theta0_{motor}"
        value = float(values.get(name, 0.0))
        if not (math.isfinite(value) and abs(value) <= bound):
            raise PlantConfigError(f"{name}: expected a finite motor position within ±{bound:g} rad, got {value!r}")
        theta0.append(value)
    if step_s is None:
        return TendonPlant(params, theta0, warn=warn)
    if isinstance(step_s, bool) or not (isinstance(step_s, (int, float)) and 0.0 < step_s <= STEP_S):
        raise PlantConfigError(f"step_s: expected a step of more than 0 and at most {STEP_S} s, got {step_s!r}")
    return TendonPlant(params, theta0, warn=warn, step_s=step_s)
