"""MicroIgesPlant.fmu: builds and validates, loads in fmpy, steps exactly like the core, refuses what it must."""

from __future__ import annotations

import contextlib
import math
from pathlib import Path
from typing import Iterator

import fmpy.fmi2 as fmi2
import numpy as np
import pytest
from fmpy import calloc, extract, free, read_model_description
from fmpy.fmi1 import FMICallException  # fmi2 raises fmi1's exception class

from cosim.packaging import fmu_build
from fmu_failure_probe import fail_then_free  # tests/: on sys.path through its conftest
from fmu_initial_dependencies import check
from plant_models import plant_spec
from plant_models.params import STEP_S


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    spec = next(s for s in fmu_build.REGISTRY if s.name == "MicroIgesPlant")
    return fmu_build.build_fmu(spec, tmp_path_factory.mktemp("fmus"))


@pytest.fixture(scope="module")
def unpacked(built, tmp_path_factory):
    return read_model_description(str(built.path)), extract(str(built.path), str(tmp_path_factory.mktemp("unzip")))


class _Messages:
    """fmi2 callbacks whose logger keeps the messages. pythonfmu passes each message as the
    format string, so no native formatting proxy is needed (fmpy's proxy is process-global)."""

    def __init__(self) -> None:
        self.messages: list[tuple[int, str]] = []
        self.callbacks = fmi2.fmi2CallbackFunctions()
        self.callbacks.logger = fmi2.fmi2CallbackLoggerTYPE(self._log)
        self.callbacks.allocateMemory = fmi2.fmi2CallbackAllocateMemoryTYPE(calloc)
        self.callbacks.freeMemory = fmi2.fmi2CallbackFreeMemoryTYPE(free)

    def _log(self, _env, _instance, status, _category, message) -> None:
        self.messages.append((int(status), (message or b"").decode("utf-8", "replace")))


@contextlib.contextmanager
def _instance(unpacked, parameters: dict[str, float | int] | None = None,
              log: _Messages | None = None) -> Iterator[tuple]:
    """An initialised FMU instance (fmpy's low-level API), terminated and freed on every path."""
    md, unzip_dir = unpacked
    vr = {v.name: v.valueReference for v in md.modelVariables}
    log = log or _Messages()
    fmu = fmi2.FMU2Slave(guid=md.guid, unzipDirectory=unzip_dir,
                         modelIdentifier=md.coSimulation.modelIdentifier, instanceName="plant")
    fmu.instantiate(callbacks=log.callbacks, loggingOn=True)
    try:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        for name, value in (parameters or {}).items():
            if name == "noise_seed":
                fmu.setInteger([vr[name]], [int(value)])
            else:
                fmu.setReal([vr[name]], [float(value)])
        fmu.exitInitializationMode()
        yield fmu, vr, log
        fmu.terminate()
    finally:
        fmu.freeInstance()  # fmpy 0.3.32: also unloads the library; never call freeLibrary after


def test_builds_and_validates_with_zero_problems(built):
    assert built.problems == ()
    assert fmu_build.validate(built.path) == []


def test_model_description_declares_every_spec_variable_with_unit_and_description(unpacked):
    md, _ = unpacked
    assert md.coSimulation.canHandleVariableCommunicationStepSize is False
    assert math.isclose(float(md.defaultExperiment.stepSize), STEP_S)
    declared = {v.name: v for v in md.modelVariables}
    assert set(declared) == {v.name for v in plant_spec.VARIABLES}
    for spec in plant_spec.VARIABLES:
        var = declared[spec.name]
        assert (var.causality, var.variability, var.type) == (spec.causality, spec.variability, spec.type)
        assert var.description == spec.description != ""
        assert var.unit == spec.unit  # None for Integers: FMI 2.0 Integers carry no unit
    assert declared["tau_W"].unit == "mN.m" and declared["rejected_commands"].variability == "discrete"


def test_steps_exactly_like_the_core_plant(unpacked):
    parameters = {"noise_seed": 11, "friction_scale": 1.3, "backlash_scale": 0.5, "theta0_W": 20.0,
                  "theta0_e1": -10.0}
    core = plant_spec.plant_from_parameters(parameters)
    real_names = list(plant_spec.REAL_OUTPUT_NAMES)
    t = STEP_S * np.arange(1, 151)
    cmd = np.tile(core.theta, (len(t), 1))
    cmd[:, 3] += 4.0 * np.sin(2.0 * t)
    cmd[:, 1] += 3.0 * np.sin(1.5 * t)
    vel = np.gradient(cmd, STEP_S, axis=0)
    with _instance(unpacked, parameters) as (fmu, vr, _log):
        cmd_vrs = [vr[n] for n in plant_spec.THETA_CMD_NAMES + plant_spec.THETA_DOT_CMD_NAMES]
        out_vrs = [vr[n] for n in real_names]
        np.testing.assert_array_equal(fmu.getReal(out_vrs), core.outputs().vector)  # after initialisation
        assert fmu.getReal([vr["tau_W"]])[0] > 0.2  # the bent wrist's elastic load, held from the start
        for k in range(len(t)):
            fmu.setReal(cmd_vrs, list(cmd[k]) + list(vel[k]))
            fmu.doStep(currentCommunicationPoint=k * STEP_S, communicationStepSize=STEP_S)
            expected = core.step(cmd[k], vel[k]).vector
            np.testing.assert_array_equal(fmu.getReal(out_vrs), expected)


def test_initial_outputs_depend_on_no_input_as_the_model_description_says(built):
    """Perturbing any input during initialization changes no output (each listing none): an
    importer that orders initialization by the declared dependencies finds no loop."""
    problems, noisy = check(str(built.path))
    assert problems == [] and noisy == set()


def test_wrong_step_size_fails_with_fmi2error_and_a_message_naming_both_values(unpacked):
    """fmi2Error, not fmi2Discard: nothing of the step was computed (plant_models.fixed_step)."""
    with _instance(unpacked) as (fmu, vr, log):
        before = fmu.getReal([vr["theta_W"]])
        with pytest.raises(FMICallException, match="status 3"):
            fmu.doStep(currentCommunicationPoint=0.0, communicationStepSize=0.02)
        assert fmu.getReal([vr["theta_W"]]) == before  # the plant did not move
        fmu.doStep(currentCommunicationPoint=0.0, communicationStepSize=STEP_S)  # the right step still works
    text = " ".join(m for _, m in log.messages)
    assert "step_size: expected 0.01 s" in text and "got 0.02 s" in text


def test_a_rounding_sized_last_step_is_a_no_op_logged_at_status_ok(unpacked):
    with _instance(unpacked, {"theta0_W": 5.0}) as (fmu, vr, log):
        fmu.setReal([vr["theta_cmd_W"]], [6.0])
        fmu.doStep(currentCommunicationPoint=0.0, communicationStepSize=STEP_S)
        outputs = [vr[n] for n in plant_spec.REAL_OUTPUT_NAMES]
        before = fmu.getReal(outputs)
        fmu.doStep(currentCommunicationPoint=STEP_S, communicationStepSize=6.2e-14)  # OMSimulator's last step
        assert fmu.getReal(outputs) == before
    assert not [m for status, m in log.messages if status > 0]
    assert "taken as a no-op" in log.messages[-1][1]


def test_invalid_parameter_fails_initialisation_naming_it(unpacked):
    """fmi2Error from exitInitializationMode (our native library), the message intact, and
    freeing the failed instance afterwards is safe (see plant_models.fmi_failure)."""
    log = _Messages()
    with pytest.raises(FMICallException, match="fmi2ExitInitializationMode failed with status 3"):
        with _instance(unpacked, {"friction_scale": -1.0, "theta0_e1": 60.0}, log):
            pass
    [(status, message)] = log.messages
    assert status == 3 and "invalid parameter: friction_scale: expected a finite number >= 0, got -1.0" in message
    assert "Traceback" not in message  # a message for the user, not a bug report


def test_bad_commands_are_counted_on_the_integer_outputs(unpacked):
    with _instance(unpacked) as (fmu, vr, log):
        fmu.setReal([vr["theta_cmd_e1"]], [float("nan")])
        for k in range(3):
            fmu.doStep(currentCommunicationPoint=k * STEP_S, communicationStepSize=STEP_S)
        fmu.setReal([vr["theta_cmd_e1"]], [100.0])
        for k in range(3, 5):
            fmu.doStep(currentCommunicationPoint=k * STEP_S, communicationStepSize=STEP_S)
        counts = fmu.getInteger([vr["rejected_commands"], vr["clamped_commands"]])
        outputs = fmu.getReal([vr[n] for n in plant_spec.REAL_OUTPUT_NAMES])
    assert counts == [3, 2]
    assert all(math.isfinite(v) for v in outputs)
    warnings = [m for status, m in log.messages if status == 1]  # fmi2Warning, once per burst
    assert len(warnings) == 2 and "expected finite values" in warnings[0] and "theta_cmd_e1" in warnings[1]


def test_the_registry_builds_from_this_repository_script(built):
    assert Path(built.path).name == "MicroIgesPlant.fmu"
    assert fmu_build.REGISTRY[0].script_path == (Path(plant_spec.__file__).parent / "micro_iges_plant_fmu.py")


def test_reset_replays_the_same_run(unpacked):
    md, unzip_dir = unpacked
    vr = {v.name: v.valueReference for v in md.modelVariables}
    log = _Messages()
    fmu = fmi2.FMU2Slave(guid=md.guid, unzipDirectory=unzip_dir,
                         modelIdentifier=md.coSimulation.modelIdentifier, instanceName="plant")
    fmu.instantiate(callbacks=log.callbacks, loggingOn=True)
    outputs = [vr[n] for n in plant_spec.REAL_OUTPUT_NAMES]

    def run() -> list[float]:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.setReal([vr["theta0_W"]], [10.0])
        fmu.exitInitializationMode()
        fmu.setReal([vr["theta_cmd_W"]], [12.0])
        for k in range(20):
            fmu.doStep(currentCommunicationPoint=k * STEP_S, communicationStepSize=STEP_S)
        return fmu.getReal(outputs)

    try:
        first = run()
        fmu.reset()
        assert run() == first  # noise included: the seed restarts
        fmu.terminate()
    finally:
        fmu.freeInstance()


def _fmpy_simulate_output(fmu: str, input_names: list[str] | None) -> str:
    """In a spawned child: what fmpy's simulate_fmu prints for a 30 ms run, with an input table
    holding ``input_names`` (their start values, held) or with none."""
    import io
    from contextlib import redirect_stdout

    from fmpy import simulate_fmu

    md = read_model_description(fmu)
    inputs = {v.name: v for v in md.modelVariables if v.causality == "input"}
    signals = None
    if input_names is not None:
        types = {"Real": np.float64, "Integer": np.int32, "Boolean": np.bool_}
        dtype = [("time", np.float64)] + [(n, types[inputs[n].type]) for n in input_names]
        row = tuple(inputs[n].start in ("true", True) if inputs[n].type == "Boolean" else float(inputs[n].start)
                    for n in input_names)
        signals = np.array([(0.0,) + row, (1.0,) + row], dtype=dtype)
    out = io.StringIO()
    with redirect_stdout(out):
        simulate_fmu(fmu, stop_time=0.03, output_interval=STEP_S, input=signals)
    return out.getvalue()


def test_fmpy_simulate_warns_only_about_inputs_its_input_table_lacks(built):
    """``fmpy simulate`` prints 'missing input for variable "cmd_valid"' when it is given an input
    table without a cmd_valid column (any input, start value or not); without a table, or with
    every input in it, it prints nothing: every input already has a start value."""
    from cosim.core.isolation import run_in_subprocess

    md = read_model_description(str(built.path))
    inputs = [v.name for v in md.modelVariables if v.causality == "input"]
    assert all(v.start is not None for v in md.modelVariables if v.causality in ("input", "parameter"))
    assert run_in_subprocess(_fmpy_simulate_output, str(built.path), None) == ""
    assert run_in_subprocess(_fmpy_simulate_output, str(built.path), inputs) == ""
    without = run_in_subprocess(_fmpy_simulate_output, str(built.path), [n for n in inputs if n != "cmd_valid"])
    assert without.strip() == 'Warning: missing input for variable "cmd_valid"'


@pytest.fixture(scope="module")
def stock_library_fmu(tmp_path_factory) -> Path:
    """MicroIgesPlant.fmu with pythonfmu 0.7.0's own native library (what a build without a C
    compiler gives): exceptions there become fmi2Fatal and freed objects were freed twice."""
    spec = next(s for s in fmu_build.REGISTRY if s.name == "MicroIgesPlant")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(fmu_build, "_native_library", lambda _name: None)
        return fmu_build.build_fmu(spec, tmp_path_factory.mktemp("stock_library")).path


def test_under_pythonfmus_library_a_refused_step_is_fatal_and_the_instance_frees_cleanly(stock_library_fmu):
    """plant_models.fmi_failure.fail_step raises out of do_step; pythonfmu's library makes that
    fmi2Fatal (it has no fmi2Error for Python) and DECREFs the slave once too often: the extra
    references keep fmi2Terminate and fmi2FreeInstance safe, and the garbage collections after
    them. A fresh interpreter per run, 6 runs (without the extra references 5 of 8 runs ended
    with SIGSEGV, measured). The child then leaves with os._exit, as every process of ours that
    loads this library does: its own exit-time crash is not ours to judge (tests/fmu_failure_probe.py)."""
    for _ in range(6):
        code, out = fail_then_free(stock_library_fmu, "MicroIgesPlant", """
            s.exitInitializationMode()
            s.doStep(0.0, 0.02)
        """, exit="os._exit")
        assert code == 0 and "FAILED fmi2DoStep failed with status 4 (fatal)" in out and "FREED" in out, out
