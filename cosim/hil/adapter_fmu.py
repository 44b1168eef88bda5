"""``HilAdapter.fmu``: the plant slot filled by a robot over UDP (thin pythonfmu wrapper).

Variables come from :mod:`cosim.hil.spec` (the plant FMU's, then the link's); the work is done by
:class:`cosim.hil.link.HilLink`. ``exit_initialization_mode`` checks the parameters, reads the
key file and opens the session (HELLO/WELCOME; the robot's first state becomes the initial
outputs). Each ``do_step`` streams the controller's plan (``theta_cmd_*``/``theta_dot_cmd_*`` as
point 0, ``plan_*_j`` as points 1..9, ``brake_decel``, ``cmd_step``; -1 means round(t/dt)) and
publishes the newest good state with its echo ``applied_step``/``applied_point``. A stale step
keeps the held state's echo: the controller sees the robot's answer did not advance.

Protocol (parameter ``protocol``: 0 auto, 2, 3): with v3, ``theta_*`` are the measured positions
corrected for the driver's sampling lag, and a link that gets no new state for ``resume_after``
(or hears that the driver restarted) resumes in a new session: meanwhile ``link_status`` is 4 and
``state_valid`` false (the last good state held); it trips only after ``reconnect_timeout`` of
reconnecting. ``link_counters`` (JSON) carries every link counter, every step.

After initialization the outputs are the robot's first state (its answer to HELLO), with
``state_valid`` true: they depend on the parameters and on no input (docs/plant-interface.md,
"Initialization").

An invalid parameter, a key file with open permissions or an unanswered HELLO fails
``exit_initialization_mode`` with fmi2Error (the importer's ``fmi2ExitInitializationMode`` fails;
fmi2Fatal in an FMU that carries pythonfmu's native library), through
:func:`plant_models.fmi_failure.reject_initialization`, which keeps a later fmi2FreeInstance
safe. A tripped watchdog fails the step it trips in with fmi2Error (fmi2Fatal under pythonfmu's
library), as any refused step (:func:`plant_models.fmi_failure.fail_step`). A communication step of
at most 1e-11 s is a no-op (``plant_models.fixed_step``): nothing is sent to the robot.
A command with a non-finite entry in point 0 is not sent: the robot is told to hold instead
(HOLD flag), counted on ``rejected_commands`` as the plant does; a non-finite later point cuts
the plan there. A step with ``cmd_valid`` false holds the same way, uncounted. Plan inputs that
are all exactly 0.0 (their start value: not connected, e.g. an older controller) are not sent:
the command goes alone, so a missed command brakes instead of driving to 0 rad.
"""

from __future__ import annotations

import json
import logging
import math
from typing import NoReturn

from pythonfmu import Fmi2Slave
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.enums import Fmi2Status

from cosim.hil import keys, spec
from cosim.hil.errors import HilConfigError, LinkError
from cosim.hil.link import HilLink, LinkConfig, LinkStatus
from cosim.hil.protocol import Hello
from plant_models import plant_spec
from plant_models.contract import BRAKE_DECEL
from plant_models.fixed_step import refuse_step
from plant_models.fmi_failure import fail_step, refused_step, reject_initialization
from plant_models.fmu_variables import pythonfmu_variable
from plant_models.params import MOTOR_NAMES, STEP_S
from plant_models.plant_params import PlantConfigError


class HilAdapter(Fmi2Slave):
    """Streams each step's plan to a robot driver and returns its measured state and echo."""

    author = "tendon-mpc-cosim"
    description = ("Hardware-in-the-loop adapter for the Micro-IGES: the plant FMU's interface, served by a "
                   "robot driver over authenticated UDP (docs/hil-protocol.md, versions 2 and 3). Fixed 10 ms step; "
                   "needs real-time pacing.")

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self.default_experiment = DefaultExperiment(start_time=0.0, step_size=STEP_S)
        self._values = spec.start_values()
        self._values[plant_spec.APPLIED_STEP_NAME] = -1
        self._link: HilLink | None = None
        self._invalid: str | None = None
        self._rejected_here = 0
        self._in_burst = False
        self._warned: set[str] = set()
        for variable in spec.VARIABLES:
            self.register_variable(pythonfmu_variable(variable, self._values))

    def log(self, msg, status=Fmi2Status.ok, category=None, debug=None):
        # FMI passes a log message as a printf format string (fmi2CallbackLogger): a bare '%' in
        # it (a path, "95%") would be read as a conversion by the importer, or crash it.
        super().log(str(msg).replace("%", "%%"), status, category, debug)

    def exit_initialization_mode(self) -> None:
        values = self._values
        try:
            plant_spec.plant_from_parameters(values)  # the robot would refuse what the plant refuses
            key_file = str(values["key_file"]).strip()
            psk = keys.load_key(key_file) if key_file else None
            config = LinkConfig(**spec.link_config_values(values), step_s=STEP_S, psk=psk)
        except (PlantConfigError, HilConfigError) as err:
            self._fail_init(f"invalid parameter: {spec.in_parameter_names(str(err))}")
        hello = Hello(step_s=STEP_S, noise_seed=int(values["noise_seed"]),
                      tau_noise_scale=values["tau_noise_scale"], friction_scale=values["friction_scale"],
                      backlash_scale=values["backlash_scale"], stiffness_scale=values["stiffness_scale"],
                      theta0_rad=tuple(values[f"theta0_{m}"] for m in MOTOR_NAMES), nonce=bytes(16))
        link = HilLink(config, report=self._report)
        try:
            link.open(hello)
        except (LinkError, HilConfigError) as err:
            # what the failed handshake saw (e.g. HELLOs answered with another key's tags) stays readable
            values[spec.LINK_COUNTERS_NAME] = json.dumps(link.link_counters(), separators=(",", ":"))
            self._fail_init(f"robot link: {err}")
        self._link = link
        self._publish()

    def _report(self, level: int, message: str) -> None:
        """The link's one-off notices (no key on loopback, a version-1 peer) into the FMI log."""
        self.log(message, Fmi2Status.error if level >= logging.ERROR else Fmi2Status.warning)

    def _fail_init(self, message: str) -> NoReturn:
        self._invalid = message
        self._values["link_status"] = int(LinkStatus.CLOSED)
        reject_initialization(self, message)  # the call fails (fmi2Error): see plant_models.fmi_failure

    def _warn_once(self, key: str, message: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self.log(message, Fmi2Status.warning)

    def do_step(self, current_time: float, step_size: float) -> bool:
        link = self._link
        refusal = refuse_step(ready=link is not None, reason=self._invalid, current_time=current_time,
                              step_size=step_size, step_name="the robot's fixed tick")
        if refusal is not None:
            return refused_step(self, refusal)  # a no-op step is taken; others fail (fmi2Error)
        values = self._values
        step = int(values[plant_spec.CMD_STEP_NAME])
        if step < 0:  # -1: no step given; this step's own count
            step = int(round(current_time / STEP_S))
        points = self._plan(values)
        valid = bool(values[plant_spec.CMD_VALID_NAME])
        finite = not valid or points is not None
        if not finite:
            self._rejected_here += 1
            if not self._in_burst:  # once per burst of faulty steps, as the plant does
                self.log(f"command at t = {current_time!r} s: expected finite values, got a non-finite entry; "
                         f"the robot is told to hold", Fmi2Status.warning)
        self._in_burst = not finite
        brake = values[plant_spec.BRAKE_DECEL_NAME]
        if not (math.isfinite(brake) and brake > 0):
            self._warn_once("brake", f"brake_decel: expected a finite deceleration > 0 rad/s2, got {brake!r}; "
                                     f"the robot is sent the contract's default {BRAKE_DECEL.start!r}")
            brake = float(BRAKE_DECEL.start)
        link.exchange(step, current_time, points, brake, hold=not (valid and finite))
        self._publish()
        if link.status == LinkStatus.TRIPPED:
            # fmi2Error, not fmi2Discard: nothing a master could retry (a shorter step, other
            # inputs) brings the link back; the robot is already braking on its own.
            fail_step(self, f"robot link watchdog tripped at t = {current_time!r} s: {link.config.host}:"
                            f"{link.config.port}: {link.trip_reason} ({link.stale_samples} stale steps so far; "
                            f"dropped: {link.drop_summary() or 'none'}). The robot follows its last plan and brakes "
                            f"to rest on its own; the run stops here.")
        return True

    def _plan(self, values: dict) -> list[tuple[list[float], list[float]]] | None:
        """The plan to stream: point 0 (the command) and the finite plan points after it; None when
        point 0 has a non-finite entry."""
        first = ([values[n] for n in plant_spec.THETA_CMD_NAMES], [values[n] for n in plant_spec.THETA_DOT_CMD_NAMES])
        if not all(math.isfinite(v) for v in first[0] + first[1]):
            return None
        later = [([values[n] for n in th], [values[n] for n in vel])
                 for th, vel in zip(plant_spec.PLAN_THETA_NAMES, plant_spec.PLAN_THETA_DOT_NAMES)]
        if all(v == 0.0 for th, vel in later for v in th + vel):
            self._warn_once("plan", "plan_* inputs are all 0 (not connected?): the command is streamed alone, "
                                    "so the robot brakes after a missed command")
            return [first]
        points = [first]
        for th, vel in later:
            if not all(math.isfinite(v) for v in th + vel):
                break  # the robot brakes past the last finite point
            points.append((th, vel))
        return points

    def _publish(self) -> None:
        link, values = self._link, self._values
        assert link is not None
        sample = link.sample()
        state = sample.state
        truth = sample.truth_valid
        vector = (list(state.theta_rad) + list(state.theta_dot_rad_s) + list(state.tau_mnm)
                  + (list(state.q_rad) + list(state.tip_m) if truth else [0.0] * (len(state.q_rad) + len(state.tip_m))))
        values.update(zip(plant_spec.REAL_OUTPUT_NAMES, vector))
        values[plant_spec.APPLIED_STEP_NAME] = state.applied_step
        values[plant_spec.APPLIED_POINT_NAME] = state.applied_point
        values["state_valid"] = sample.status != LinkStatus.RECONNECTING  # v3 resume: the held state is not new
        values["rejected_commands"] = state.rejected + self._rejected_here
        values["clamped_commands"] = state.clamped
        values["link_status"] = int(sample.status)
        values["stale_samples"] = sample.stale_samples
        values["rtt"] = sample.rtt_ms if math.isfinite(sample.rtt_ms) else 0.0
        values["dropped_packets"] = link.dropped
        values["auth_dropped"] = link.auth_dropped
        values["truth_available"] = int(truth)
        values[spec.SAMPLE_TIME_NAME] = state.t_s + getattr(state, "sample_lag_ns", 0) * 1e-9
        values[spec.LINK_COUNTERS_NAME] = json.dumps(link.link_counters(), separators=(",", ":"))

    def terminate(self) -> None:
        if self._link is not None:
            link = self._link
            self.log(f"robot link closed: {link.stale_samples} stale steps; counters "
                     f"{dict(sorted(link.counters.items()))}", Fmi2Status.ok)
            link.close()
