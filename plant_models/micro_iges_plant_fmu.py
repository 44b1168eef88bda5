"""``MicroIgesPlant.fmu``: the simulated Micro-IGES as an FMI 2.0 co-simulation slave (pythonfmu).

A thin wrapper around :class:`plant_models.transmission.TendonPlant`. The variables (names,
causality, units, descriptions, start values) come from :mod:`plant_models.plant_spec`. The
plant is built in ``exit_initialization_mode`` from the parameters. The step is fixed at 10 ms
(``plant_models.fixed_step``): a rounding-sized step (<= 1e-11 s) is a no-op returning fmi2OK,
another ``step_size`` fails the step with fmi2Error without moving the plant.

After initialization the outputs are the plant at rest at ``theta0_*`` (``state_valid`` true,
``applied_step`` -1): they depend on the parameters and on no input, so a master may read them
before it has set any input (docs/plant-interface.md, "Initialization").

Invalid parameters fail ``exit_initialization_mode`` with fmi2Error (fmi2Fatal in an FMU that
carries pythonfmu's native library), the message naming the parameter, its value and what is
expected; :func:`plant_models.fmi_failure.reject_initialization` keeps the importer's later
fmi2FreeInstance safe with either library. A ``do_step`` after it is refused with fmi2Error.

``__init__`` only registers variables: pythonfmu runs it at build time, at instantiate and at
reset. Build with ``python -m cosim build`` (bundles ``plant_models`` and post-processes the
model description).
"""

from __future__ import annotations


from pythonfmu import Fmi2Slave
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.enums import Fmi2Status

from plant_models import plant_spec
from plant_models.fixed_step import refuse_step
from plant_models.fmi_failure import refused_step, reject_initialization
from plant_models.fmu_variables import pythonfmu_variable
from plant_models.params import STEP_S
from plant_models.plant_params import PlantConfigError


class MicroIgesPlant(Fmi2Slave):
    """Six servoed motors, tendon pairs with stretch, backlash and friction, and the flexible section."""

    author = "tendon-mpc-cosim"
    description = ("Micro-IGES tendon-driven surgical tool, simulated: motor position servos, tendon "
                   "elasticity, backlash and capstan friction, flexible-section stiffness; measured "
                   "motor torques in mN.m with seeded sensor noise. Fixed 10 ms step.")

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self.default_experiment = DefaultExperiment(start_time=0.0, step_size=STEP_S)
        self._values = plant_spec.start_values()
        self._plant = None
        self._invalid: str | None = None  # the parameter error, if initialisation rejected them
        self._values[plant_spec.APPLIED_STEP_NAME] = -1  # nothing applied before the first step
        for spec in plant_spec.VARIABLES:
            self.register_variable(pythonfmu_variable(spec, self._values))

    def log(self, msg, status=Fmi2Status.ok, category=None, debug=None):
        # FMI passes a log message as a printf format string (fmi2CallbackLogger): a bare '%' in
        # it (a path, "95%") would be read as a conversion by the importer, or crash it.
        super().log(str(msg).replace("%", "%%"), status, category, debug)

    def exit_initialization_mode(self) -> None:
        try:
            self._plant = plant_spec.plant_from_parameters(self._values, warn=self._warn)
        except PlantConfigError as err:
            self._invalid = f"invalid parameter: {err}"
            reject_initialization(self, self._invalid)  # the call fails (fmi2Error): see plant_models.fmi_failure
        self._publish()

    def do_step(self, current_time: float, step_size: float) -> bool:
        refusal = refuse_step(ready=self._plant is not None, reason=self._invalid, current_time=current_time,
                              step_size=step_size, step_name="the plant's fixed step")
        if refusal is not None:
            return refused_step(self, refusal)  # a no-op step is taken; others fail (fmi2Error)
        values = self._values
        valid = bool(values[plant_spec.CMD_VALID_NAME])
        self._plant.step([values[n] for n in plant_spec.THETA_CMD_NAMES],
                         [values[n] for n in plant_spec.THETA_DOT_CMD_NAMES], valid=valid)
        if valid:
            # Stepped in lock-step with the controller, the plant always has this step's command:
            # it applies point 0 and echoes it (the streamed plan_* inputs are for a robot on its
            # own clock, which may miss a command). No cmd_step given: this step's own count.
            step = int(values[plant_spec.CMD_STEP_NAME])
            values[plant_spec.APPLIED_STEP_NAME] = step if step >= 0 else int(round(current_time / STEP_S))
            values[plant_spec.APPLIED_POINT_NAME] = 0
        self._publish()
        return True

    def _publish(self) -> None:
        values, plant = self._values, self._plant
        values.update(zip(plant_spec.REAL_OUTPUT_NAMES, plant.outputs().vector.tolist()))
        values["state_valid"] = True  # a simulated plant always knows its state
        values["rejected_commands"] = plant.rejected_commands
        values["clamped_commands"] = plant.clamped_commands

    def _warn(self, message: str) -> None:
        self.log(message, Fmi2Status.warning)
