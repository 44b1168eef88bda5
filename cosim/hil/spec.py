"""The HIL adapter FMU's variable list (``HilAdapter.fmu``): the plant FMU's, then the link's.

First every variable of :mod:`plant_models.plant_spec` with the same name, causality,
variability, type and unit (the contract inputs and outputs, the truth outputs, the two command
counters, the plant parameters), so a controller cannot tell the adapter from the simulated
plant; a conformance test compares the two modelDescriptions. Only descriptions change, to say
where a value comes from on hardware. Then the adapter's own parameters (robot address,
timeouts, key file, protocol version, resume timing) and outputs (link status, stale-sample
count, round trip, dropped and unauthenticated datagrams, truth availability, every link counter
as JSON).

The plant parameters are sent to the robot in HELLO: a simulator (``python -m cosim emulate``)
applies them all; a real robot driver ignores the simulation-only ones (noise seed, scales) and
does not move because of ``theta0_*`` (see ``docs/hil-protocol.md``).
"""

from __future__ import annotations

import dataclasses
from typing import Mapping

from plant_models import plant_spec
from plant_models.contract import PLANT_TRUTH_OUTPUTS
from plant_models.model_structure import Dependencies
from plant_models.params import MOTOR_NAMES

#: The output with the robot's own time of each sample (the tracking report's measured rates).
SAMPLE_TIME_NAME = "sample_time"
#: The String output with the link's counters (JSON); the master copies it into run.json as "link".
LINK_COUNTERS_NAME = "link_counters"

#: The robot port when none is given (any free UDP port; the emulator's default too).
DEFAULT_PORT = 47810


_TRUTH = {s.name for s in PLANT_TRUTH_OUTPUTS}
#: The measured motor positions: v3 corrects them for the driver's sampling lag.
_THETA_OUTPUTS = frozenset(f"theta_{m}" for m in MOTOR_NAMES)
if not _THETA_OUTPUTS <= set(plant_spec.REAL_OUTPUT_NAMES):
    raise RuntimeError("the plant's motor position outputs are no longer named theta_<motor>")
_HARDWARE_NOTES = {
    "rejected_commands": "commands the robot driver rejected (a non-finite entry): it held the last valid "
                         "position with zero velocity feed-forward; as the driver counts them",
    "clamped_commands": "commands the robot driver clamped to its position or velocity limits; as the driver "
                        "counts them",
}


def _describe(spec: plant_spec.VariableSpec) -> str:
    if spec.name in _TRUTH:
        return f"{spec.description}, as the robot reports it; 0 when it does not (truth_available = 0)"
    if spec.name in _HARDWARE_NOTES:
        return _HARDWARE_NOTES[spec.name]
    if spec.name in _THETA_OUTPUTS:
        return (f"{spec.description}; as the robot measured it, with protocol v3 corrected to the time of the "
                f"plan point it echoes: theta - theta_dot * sample_lag (the driver's sampling lag)")
    if spec.causality == "parameter":
        return f"sent to the robot at session start (a simulator applies it, a real robot ignores it): {spec.description}"
    return spec.description


def _from_plant(spec: plant_spec.VariableSpec) -> plant_spec.VariableSpec:
    return dataclasses.replace(spec, description=_describe(spec))


def _parameter(name: str, typ: str, unit: str | None, start, description: str) -> plant_spec.VariableSpec:
    return plant_spec.VariableSpec(name=name, causality="parameter", variability="fixed", type=typ, unit=unit,
                                   start=start, description=description)


def _output(name: str, typ: str, unit: str | None, description: str) -> plant_spec.VariableSpec:
    variability = "continuous" if typ == "Real" else "discrete"
    # pythonfmu writes a String output's start (its value before initialization): empty
    return plant_spec.VariableSpec(name=name, causality="output", variability=variability, type=typ, unit=unit,
                                   start="" if typ == "String" else None, description=description)


#: The plant FMU's variables, in its registration order.
PLANT_VARIABLES: tuple[plant_spec.VariableSpec, ...] = tuple(_from_plant(v) for v in plant_spec.VARIABLES)
#: The adapter's own parameters.
LINK_PARAMETERS: tuple[plant_spec.VariableSpec, ...] = (
    _parameter("host", "String", None, "127.0.0.1", "IPv4 address or host name of the robot driver"),
    _parameter("port", "Integer", None, DEFAULT_PORT, "UDP port of the robot driver"),
    _parameter("reply_timeout", "Real", "s", 0.005,
               "per step, the longest wait for a new state when none has arrived yet"),
    _parameter("watchdog_timeout", "Real", "s", 0.2,
               "no new state for this long trips the link: the step fails and the run stops"),
    _parameter("connect_timeout", "Real", "s", 2.0, "the longest wait for the robot's answer to HELLO"),
    _parameter("key_file", "String", None, "",
               "pre-shared key file (at least 32 hex digits, mode 0600; 'python -m cosim hil-key F' writes one); "
               "empty: no key, allowed only when the robot is on loopback"),
    _parameter("protocol", "Integer", None, 0,
               "HIL protocol version: 0 auto (a v3 and a v2 HELLO at every round, the driver's answer decides), "
               "2 or 3 that version only"),
    _parameter("resume_after", "Real", "s", 0.08,
               "v3: no new state for this long starts a resume (a new session while the old one's commands go on; "
               "state_valid false meanwhile); at or above watchdog_timeout the watchdog trips first"),
    _parameter("reconnect_timeout", "Real", "s", 1.0,
               "v3: reconnecting for this long without success trips the link: the step fails and the run stops"),
)
#: The adapter's own outputs.
LINK_OUTPUTS: tuple[plant_spec.VariableSpec, ...] = (
    _output("link_status", "Integer", None,
            "0 fresh state this step; 1 stale (no new state: the last good one is held); 2 watchdog tripped; "
            "3 no session; 4 reconnecting (v3 resume: the last good state is held, state_valid false)"),
    _output("stale_samples", "Integer", None, "steps so far that held the last good state"),
    _output("rtt", "Real", "ms", "round trip of the newest state: from sending the command it echoes to its "
                                 "arrival, including the robot's wait for its tick; 0 before the first"),
    _output("dropped_packets", "Integer", None,
            "received datagrams dropped so far: bad size, magic, version or tag, unknown session, non-finite, "
            "replayed, duplicate or late"),
    _output("auth_dropped", "Integer", None,
            "of those, the datagrams that could not be authenticated as new: a tag that does not match (forged, "
            "corrupted, another key), an unknown session, or a replay"),
    _output("truth_available", "Integer", None, "1 when the robot sends the true joint angles and tip (a "
                                                "simulator), 0 when q_* and tip_* are placeholders"),
    _output(SAMPLE_TIME_NAME, "Real", "s",
            "the robot's own time of the newest state: its session time t_s plus the sampling lag (v3), so "
            "that rates are taken over the time between the robot's samples, not the master's steps (a "
            "held state repeats it; a new session starts it again); 0 before the first"),
    _output(LINK_COUNTERS_NAME, "String", None,
            "the link's counters as a JSON object, updated every step: protocol (2 or 3), tick_ms (the driver's "
            "tick), auth_dropped, dropped (per drop reason, non-zero only), stale_samples, late_samples (states "
            "dropped as duplicate or late, or superseded within a step), missed_commands, interp_clamps, "
            "missed_ticks (the driver's own, from its newest state; 0 with v2), restarts (driver restarts seen), "
            "resumed (sessions resumed), reconnecting_steps; the master copies its final value into run.json "
            "as \"link\""),
)
#: Every variable, in registration order.
VARIABLES: tuple[plant_spec.VariableSpec, ...] = PLANT_VARIABLES + LINK_PARAMETERS + LINK_OUTPUTS

PLANT_PARAMETER_NAMES: tuple[str, ...] = plant_spec.PARAMETER_NAMES
LINK_PARAMETER_NAMES: tuple[str, ...] = tuple(v.name for v in LINK_PARAMETERS)



def output_dependencies() -> dict[str, Dependencies]:
    """What every output depends on (see :mod:`plant_models.model_structure`): no input, neither
    within a step nor at initialization, which reads every parameter (the plant's go to the robot
    in HELLO, the link's open the session) and publishes the robot's first state; so every output
    depends on every parameter. The echo too: the robot reports it, it is not a constant here."""
    parameters = tuple(v.name for v in VARIABLES if v.causality == "parameter")
    return {v.name: Dependencies(initial=parameters) for v in VARIABLES if v.causality == "output"}


def start_values() -> dict[str, float | int | bool | str]:
    """Start values of inputs and parameters; 0 (0.0, false) for outputs."""
    return plant_spec.start_values(VARIABLES)


#: The adapter parameter behind each :class:`cosim.hil.link.LinkConfig` field (the key aside).
_LINK_FIELDS = {"host": "host", "port": "port", "reply_timeout": "reply_timeout_s",
                "watchdog_timeout": "watchdog_timeout_s", "connect_timeout": "connect_timeout_s",
                "protocol": "protocol", "resume_after": "resume_after_s", "reconnect_timeout": "reconnect_timeout_s"}


def link_config_values(values: Mapping[str, object]) -> dict[str, object]:
    """The :class:`cosim.hil.link.LinkConfig` keyword arguments for the FMU's parameter values
    (all but the key, which :func:`cosim.hil.keys.load_key` reads from ``key_file``)."""
    return {field: values[parameter] for parameter, field in _LINK_FIELDS.items()}


def in_parameter_names(message: str) -> str:
    """A :class:`~cosim.hil.link.LinkConfigError` message with the field it starts with
    (``resume_after_s: ...``) named as the adapter's parameter (``resume_after: ...``)."""
    for parameter, field in _LINK_FIELDS.items():
        if message.startswith(f"{field}:"):
            return parameter + message[len(field):]
    return message
