"""``HilAdapter.fmu``: the plant slot filled by a robot over UDP (thin pythonfmu wrapper).

Variables come from :mod:`cosim.hil_spec` (the plant FMU's, then the link's); the work is done by
:class:`cosim.hil_link.HilLink`. ``exit_initialization_mode`` checks the parameters and opens the
session (HELLO, the robot's first state becomes the initial outputs). Each ``do_step`` sends the
command and publishes the newest good state.

Failures are logged and make ``do_step`` return False (fmi2Discard), never raise: pythonfmu
0.7.0 turns an exception in ``exit_initialization_mode`` into fmi2Fatal and, after a log call, a
segfault in the importer (see ``plant_models/micro_iges_plant_fmu.py``). So an invalid
parameter or an unanswered HELLO is logged at initialisation and repeated by every step, which
fails; a tripped watchdog fails the step it trips in, with the link counters in the message.
A command with a non-finite entry is not sent: the robot is told to hold instead (HOLD flag),
counted on ``rejected_commands`` as the plant does. A step with ``cmd_valid`` false holds the
same way, uncounted (no command was sent). ``state_valid`` is true from the session's first
state on: every published state came from the robot.
"""

from __future__ import annotations

import math

from pythonfmu import Fmi2Slave
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.enums import Fmi2Status

from cosim import hil_spec
from cosim.hil_link import HilLink, LinkConfig, LinkConfigError, LinkError, LinkStatus
from cosim.hil_protocol import Hello
from plant_models import plant_spec
from plant_models.fixed_step import refuse_step
from plant_models.fmu_variables import pythonfmu_variable
from plant_models.params import STEP_S
from plant_models.plant_params import PlantConfigError

class HilAdapter(Fmi2Slave):
    """Sends each step's motor command to a robot driver and returns its measured state."""

    author = "tendon-mpc-cosim"
    description = ("Hardware-in-the-loop adapter for the Micro-IGES: the plant FMU's interface, served by a "
                   "robot driver over UDP (docs/hil-protocol.md). Fixed 10 ms step; needs real-time pacing.")

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self.default_experiment = DefaultExperiment(start_time=0.0, step_size=STEP_S)
        self._values = hil_spec.start_values()
        self._link: HilLink | None = None
        self._invalid: str | None = None
        self._rejected_here = 0
        self._in_burst = False
        for spec in hil_spec.VARIABLES:
            self.register_variable(pythonfmu_variable(spec, self._values))

    def log(self, msg, status=Fmi2Status.ok, category=None, debug=None):
        # FMI passes a log message as a printf format string (fmi2CallbackLogger): a bare '%' in
        # it (a path, "95%") would be read as a conversion by the importer, or crash it.
        super().log(str(msg).replace("%", "%%"), status, category, debug)

    def exit_initialization_mode(self) -> None:
        values = self._values
        try:
            plant_spec.plant_from_parameters(values)  # the robot would refuse what the plant refuses
            config = LinkConfig(**hil_spec.link_config_values(values), step_s=STEP_S)
        except (PlantConfigError, LinkConfigError) as err:
            self._fail_init(f"invalid parameter: {err}")
            return
        hello = Hello(step_s=STEP_S, noise_seed=int(values["noise_seed"]),
                      tau_noise_scale=values["tau_noise_scale"], friction_scale=values["friction_scale"],
                      backlash_scale=values["backlash_scale"], stiffness_scale=values["stiffness_scale"],
                      theta0_rad=tuple(values[f"theta0_{m}"] for m in _MOTORS))
        link = HilLink(config)
        try:
            link.open(hello)
        except LinkError as err:
            self._fail_init(f"robot link: {err}")
            return
        self._link = link
        self._publish()

    def _fail_init(self, message: str) -> None:
        self._invalid = message
        self._values["link_status"] = int(LinkStatus.CLOSED)
        self.log(message, Fmi2Status.error)  # no raise: see the module docstring

    def do_step(self, current_time: float, step_size: float) -> bool:
        link = self._link
        refusal = refuse_step(ready=link is not None, reason=self._invalid, current_time=current_time,
                              step_size=step_size, step_name="the robot's fixed tick")
        if refusal is not None:
            self.log(refusal.message, Fmi2Status[refusal.status])
            return False
        values = self._values
        step = int(round(current_time / STEP_S))
        cmd = [values[n] for n in plant_spec.THETA_CMD_NAMES]
        vel = [values[n] for n in plant_spec.THETA_DOT_CMD_NAMES]
        valid = bool(values[plant_spec.CMD_VALID_NAME])
        finite = not valid or all(math.isfinite(v) for v in cmd + vel)
        if not finite:
            self._rejected_here += 1
            if not self._in_burst:  # once per burst of faulty steps, as the plant does
                self.log(f"command at t = {current_time!r} s: expected finite values, got a non-finite entry; "
                         f"the robot is told to hold", Fmi2Status.warning)
        self._in_burst = not finite
        link.exchange(step, current_time, cmd, vel, hold=not (valid and finite))
        self._publish()
        if link.status == LinkStatus.TRIPPED:
            self.log(f"robot link watchdog tripped at t = {current_time!r} s: no new state from "
                     f"{link.config.host}:{link.config.port} for more than {link.config.watchdog_timeout_s:g} s "
                     f"({link.stale_samples} stale steps so far; dropped: {link.drop_summary() or 'none'}). "
                     f"The robot holds on its own command watchdog; the run stops here.", Fmi2Status.error)
            return False
        return True

    def _publish(self) -> None:
        link, values = self._link, self._values
        assert link is not None
        sample = link.sample()
        state = sample.state
        truth = sample.truth_valid
        vector = (list(state.theta_rad) + list(state.theta_dot_rad_s) + list(state.tau_mnm)
                  + (list(state.q_rad) + list(state.tip_m) if truth else [0.0] * (len(state.q_rad) + len(state.tip_m))))
        values.update(zip(plant_spec.REAL_OUTPUT_NAMES, vector))
        values["state_valid"] = True
        values["rejected_commands"] = state.rejected + self._rejected_here
        values["clamped_commands"] = state.clamped
        values["link_status"] = int(sample.status)
        values["stale_samples"] = sample.stale_samples
        values["rtt"] = sample.rtt_ms if math.isfinite(sample.rtt_ms) else 0.0
        values["dropped_packets"] = link.dropped
        values["truth_available"] = int(truth)

    def terminate(self) -> None:
        if self._link is not None:
            link = self._link
            self.log(f"robot link closed: {link.stale_samples} stale steps; counters "
                     f"{dict(sorted(link.counters.items()))}", Fmi2Status.ok)
            link.close()


_MOTORS = tuple(n.removeprefix("theta_cmd_") for n in plant_spec.THETA_CMD_NAMES)
