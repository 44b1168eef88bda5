"""What the robot emulator drives: the plant contract (:class:`EmulatedPlant`, its
:class:`PlantReading`) and its implementations: the plant FMU through fmpy (:class:`FmuPlant`,
10 ms steps, the FMU's fixed step) and the plant model the FMU wraps, in process, at any driver
tick of 1 to 10 ms (:class:`ModelPlant`)."""

from __future__ import annotations

import collections
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, Sequence

from cosim.hil.errors import PlantError
from cosim.hil.protocol import Hello

log = logging.getLogger("cosim.hil.emulator")  # the emulator's one logger, where its CLI and tests listen

__all__ = ["EmulatedPlant", "FmuPlant", "ModelPlant", "PlantReading", "plant_for_tick"]


@dataclass(frozen=True, kw_only=True)
class PlantReading:
    """One measurement: theta (5, rad), theta_dot (5, rad/s), tau (6, mN.m), q (8, rad), tip (3, m)
    and the plant's command counters. ``truth``: q and tip are true values."""

    theta_rad: tuple[float, ...]
    theta_dot_rad_s: tuple[float, ...]
    tau_mnm: tuple[float, ...]
    q_rad: tuple[float, ...]
    tip_m: tuple[float, ...]
    rejected: int = 0
    clamped: int = 0
    truth: bool = True


class EmulatedPlant(Protocol):
    """What the emulator drives: restart with a HELLO's parameters, step one tick with a servo
    target (theta_cmd (5, rad): the position for the end of the tick; theta_dot_cmd (5, rad/s))."""

    def start(self, hello: Hello) -> PlantReading: ...

    def step(self, theta_cmd_rad: Sequence[float], theta_dot_cmd_rad_s: Sequence[float]) -> PlantReading: ...

    def close(self) -> None: ...


def _hello_values(hello: Hello) -> dict[str, float]:
    """The plant parameters a HELLO carries, by the plant FMU's parameter names."""
    from plant_models.params import MOTOR_NAMES

    values = {"noise_seed": hello.noise_seed, "tau_noise_scale": hello.tau_noise_scale,
              "friction_scale": hello.friction_scale, "backlash_scale": hello.backlash_scale,
              "stiffness_scale": hello.stiffness_scale}
    values.update({f"theta0_{m}": v for m, v in zip(MOTOR_NAMES, hello.theta0_rad)})
    return values


class ModelPlant:
    """The plant model the plant FMU wraps (:class:`plant_models.transmission.TendonPlant`), run in
    process and stepped every ``step_s``: a driver tick other than the FMU's fixed 10 ms (the FMU
    refuses any other step). Restarted with a HELLO's parameters at each :meth:`start`."""

    def __init__(self, *, step_s: float) -> None:
        from plant_models import plant_spec

        self.step_s = step_s
        self._spec = plant_spec
        self._plant = None

    def start(self, hello: Hello) -> PlantReading:
        from plant_models.plant_params import PlantConfigError

        try:
            self._plant = self._spec.plant_from_parameters(_hello_values(hello), step_s=self.step_s,
                                                           warn=lambda m: log.warning("plant: %s", m))
        except PlantConfigError as exc:
            raise PlantError(f"invalid HELLO parameter: {exc}") from exc
        return self._read()

    def step(self, theta_cmd_rad: Sequence[float], theta_dot_cmd_rad_s: Sequence[float]) -> PlantReading:
        if self._plant is None:
            raise PlantError("step before start")
        self._plant.step(list(theta_cmd_rad), list(theta_dot_cmd_rad_s))
        return self._read()

    def _read(self) -> PlantReading:
        assert self._plant is not None
        v = self._plant.outputs().vector.tolist()
        return PlantReading(theta_rad=tuple(v[0:5]), theta_dot_rad_s=tuple(v[5:10]), tau_mnm=tuple(v[10:16]),
                            q_rad=tuple(v[16:24]), tip_m=tuple(v[24:27]), rejected=self._plant.rejected_commands,
                            clamped=self._plant.clamped_commands)

    def close(self) -> None:
        self._plant = None


class FmuPlant:
    """``MicroIgesPlant.fmu`` (or any FMU with the plant's variables) as an :class:`EmulatedPlant`.

    The instance is created at the first :meth:`start` and reset at each later one. It is
    terminated but never freed: pythonfmu's free corrupts the interpreter (see cosim.core.master's docstring), and
    the CLI leaves with os._exit.
    """

    def __init__(self, fmu: Path, *, step_s: float = 0.01) -> None:
        from fmpy import extract, read_model_description

        fmu = Path(fmu)
        if not fmu.is_file():
            raise PlantError(f"plant FMU {fmu} does not exist (build it with 'python -m cosim build')")
        self.step_s = step_s
        self._md = read_model_description(str(fmu))
        self._unzip = extract(str(fmu))
        self._vr = {v.name: v.valueReference for v in self._md.modelVariables}
        from plant_models import plant_spec

        self._spec = plant_spec
        missing = [n for n in plant_spec.VARIABLES if n.name not in self._vr]
        if missing:
            raise PlantError(f"{fmu}: not a plant FMU, it lacks {[v.name for v in missing][:5]}")
        self._in = [self._vr[n] for n in plant_spec.THETA_CMD_NAMES + plant_spec.THETA_DOT_CMD_NAMES]
        self._out = [self._vr[n] for n in plant_spec.REAL_OUTPUT_NAMES]
        self._counters = [self._vr[n] for n in plant_spec.COUNTER_NAMES]
        self._fmu = None
        self._k = 0
        self._messages: collections.deque[str] = collections.deque(maxlen=50)
        self._callbacks = None
        self._state = "none"

    def _make_callbacks(self):
        from fmpy import calloc, free
        from fmpy import fmi2

        cb = fmi2.fmi2CallbackFunctions()
        cb.logger = fmi2.fmi2CallbackLoggerTYPE(self._on_log)
        cb.allocateMemory = fmi2.fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2.fmi2CallbackFreeMemoryTYPE(free)
        return cb

    def _on_log(self, _env, _instance, status, _category, message) -> None:
        text = (message or b"").decode("utf-8", "replace")
        self._messages.append(text)
        log.log(logging.WARNING if status >= 1 else logging.DEBUG, "plant FMU: %s", text)

    def start(self, hello: Hello) -> PlantReading:
        from fmpy.fmi1 import FMICallException
        from fmpy.fmi2 import FMU2Slave

        from plant_models.plant_params import PlantConfigError

        values = _hello_values(hello)
        try:
            self._spec.plant_from_parameters(values)  # refuse before the FMU would
        except PlantConfigError as exc:
            raise PlantError(f"invalid HELLO parameter: {exc}") from exc
        try:
            if self._fmu is None:
                self._callbacks = self._make_callbacks()
                self._fmu = FMU2Slave(guid=self._md.guid, unzipDirectory=self._unzip,
                                      modelIdentifier=self._md.coSimulation.modelIdentifier, instanceName="robot")
                self._fmu.instantiate(callbacks=self._callbacks, loggingOn=True)
            elif self._state == "initialized":
                self._fmu.reset()
            fmu = self._fmu
            fmu.setupExperiment(startTime=0.0)
            fmu.enterInitializationMode()
            fmu.setInteger([self._vr["noise_seed"]], [int(hello.noise_seed)])
            names = [n for n in values if n != "noise_seed"]
            fmu.setReal([self._vr[n] for n in names], [float(values[n]) for n in names])
            fmu.setReal(self._in, list(hello.theta0_rad) + [0.0] * len(hello.theta0_rad))
            fmu.exitInitializationMode()
        except FMICallException as exc:
            self._state = "failed"
            raise PlantError(f"plant FMU refused to start: {exc}; log: {list(self._messages)}") from exc
        self._state = "initialized"
        self._k = 0
        return self._read()

    def step(self, theta_cmd_rad: Sequence[float], theta_dot_cmd_rad_s: Sequence[float]) -> PlantReading:
        from fmpy.fmi1 import FMICallException

        if self._fmu is None or self._state != "initialized":
            raise PlantError("step before start")
        try:
            self._fmu.setReal(self._in, list(theta_cmd_rad) + list(theta_dot_cmd_rad_s))
            self._fmu.doStep(currentCommunicationPoint=self._k * self.step_s, communicationStepSize=self.step_s)
        except FMICallException as exc:
            self._state = "failed"
            raise PlantError(f"plant FMU step {self._k} failed: {exc}; log: {list(self._messages)}") from exc
        self._k += 1
        return self._read()

    def _read(self) -> PlantReading:
        assert self._fmu is not None
        v = self._fmu.getReal(self._out)
        rejected, clamped = self._fmu.getInteger(self._counters)
        return PlantReading(theta_rad=tuple(v[0:5]), theta_dot_rad_s=tuple(v[5:10]), tau_mnm=tuple(v[10:16]),
                            q_rad=tuple(v[16:24]), tip_m=tuple(v[24:27]), rejected=rejected, clamped=clamped)

    def close(self) -> None:
        """Terminate the instance (never freed, see the class docstring) and remove the unzipped files."""
        import shutil

        if self._fmu is not None and self._state == "initialized":
            self._fmu.terminate()
            self._state = "terminated"
        shutil.rmtree(self._unzip, ignore_errors=True)


def plant_for_tick(fmu: Path, tick_ms: float) -> EmulatedPlant:
    """The plant of a driver ticking every ``tick_ms``: the plant FMU ``fmu`` at 10 ms; at another
    tick the model it wraps, in process (:class:`ModelPlant`), since the FMU refuses any step but
    its fixed 10 ms. Raises PlantError for a missing FMU."""
    if tick_ms == 10.0:
        return FmuPlant(fmu, step_s=0.01)
    log.info("driver tick %g ms: the plant model runs in process (the plant FMU steps 10 ms only)", tick_ms)
    return ModelPlant(step_s=tick_ms / 1e3)
