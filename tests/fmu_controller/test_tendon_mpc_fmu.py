"""TendonMpc.fmu through fmpy: validation, parameter rejection, garbage inputs, step size, closed loop."""

from __future__ import annotations

import ast
import json
import math
import subprocess
import sys
import zipfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
from fmpy.validation import validate_fmu
from fmu_initial_dependencies import check  # tests/: on sys.path through its conftest

from cosim.core.errors import RunFailed
from cosim.core.paths import REPO_ROOT
from cosim.core.bundles import read_bundle_manifest, tree_digest
from cosim.core.master import run_system
from cosim.paper.scenarios import start_posture_rad, system_path
from cosim.core.system import load_system
from fmu_controller.controller_spec import CONTROLLER_INPUTS, CONTROLLER_OUTPUTS
from plant_models.params import MOTOR_NAMES, THETA_MAX_RAD

pytestmark = pytest.mark.reliability


@contextmanager
def controller(project_fmus, **parameters):
    """An initialized TendonMpc instance (fmpy low-level API) with ``parameters`` set."""
    path = str(project_fmus / "TendonMpc.fmu")
    md = read_model_description(path)
    vr = {v.name: v.valueReference for v in md.modelVariables}
    slave = FMU2Slave(guid=md.guid, unzipDirectory=extract(path), modelIdentifier="TendonMpc",
                      instanceName="controller")
    slave.instantiate(loggingOn=False)
    slave.setupExperiment(startTime=0.0)
    theta0 = start_posture_rad()
    slave.setReal([vr[f"theta_{m}"] for m in MOTOR_NAMES], list(theta0))
    for name, value in parameters.items():
        if isinstance(value, str):
            slave.setString([vr[name]], [value])
        elif isinstance(value, int):
            slave.setInteger([vr[name]], [value])
        else:
            slave.setReal([vr[name]], [float(value)])
    slave.enterInitializationMode()
    slave.exitInitializationMode()
    try:
        yield slave, vr, theta0
    finally:
        slave.terminate()  # not freed: see cosim.core.master on pythonfmu's free-instance crash


def _commands(slave, vr):
    get = lambda stem: np.array(slave.getReal([vr[f"{stem}_{m}"] for m in MOTOR_NAMES]))  # noqa: E731
    return get("theta_cmd"), get("theta_dot_cmd"), get("theta_ddot_cmd")


def test_the_controller_fmu_validates_with_units_and_fixed_step(project_fmus):
    path = project_fmus / "TendonMpc.fmu"
    assert validate_fmu(str(path)) == []
    md = read_model_description(str(path))
    assert md.coSimulation.canHandleVariableCommunicationStepSize is False
    reals = [v for v in md.modelVariables if v.type == "Real"]
    assert reals and all(v.unit or v.declaredType for v in reals)
    names = {v.name for v in md.modelVariables}
    assert {s.name for s in CONTROLLER_INPUTS} <= names


def test_initial_command_depends_on_exactly_the_measured_positions(project_fmus):
    """At initialization the held command (theta_cmd_*, plan_theta_*) reads the five theta_* inputs
    and nothing else; every other input leaves every output unchanged, as the model description says."""
    problems, noisy = check(str(project_fmus / "TendonMpc.fmu"))
    assert problems == [] and noisy == set()


@pytest.mark.parametrize("parameter, value, needle", [
    ("N", 0, "parameter N"),
    ("w_a", -1.0, "parameter w_a"),
    ("theta_max_e1", -3.0, "parameter theta_max_e1"),
    ("theta_ddot_max", 0.0, "parameter theta_ddot_max"),
    ("qp_backend", "gurobi", "parameter qp_backend"),
    ("model_file", "/nonexistent/model.npz", "/nonexistent/model.npz"),
])
def test_invalid_parameters_are_rejected_at_initialization_naming_them(project_fmus, tmp_path, parameter, value,
                                                                       needle):
    system = load_system(system_path(2), fmu_dir=project_fmus, stop_time_s=0.05,
                         overrides=[f"controller.{parameter}={json.dumps(value)}"])
    with pytest.raises(RunFailed) as info:
        run_system(system, tmp_path)
    assert needle in str(info.value.__cause__)
    assert "controller" in str(info.value.__cause__)


def test_a_wrong_step_size_fails_with_fmi2error(project_fmus):
    from fmpy.fmi1 import FMICallException

    with controller(project_fmus) as (slave, vr, _):
        with pytest.raises(FMICallException, match="status 3"):
            slave.doStep(currentCommunicationPoint=0.0, communicationStepSize=0.02)


def test_a_rounding_sized_last_step_is_a_no_op(project_fmus):
    with controller(project_fmus) as (slave, vr, _):
        slave.doStep(currentCommunicationPoint=0.0, communicationStepSize=0.01)
        outputs = [v for name, v in vr.items() if name in {s.name for s in CONTROLLER_OUTPUTS}]
        before = slave.getReal(outputs), slave.getInteger([vr["cmd_step"], vr["status"], vr["iterations"]])
        slave.doStep(currentCommunicationPoint=0.01, communicationStepSize=6.2e-14)  # OMSimulator's last step
        assert (slave.getReal(outputs), slave.getInteger([vr["cmd_step"], vr["status"], vr["iterations"]])) == before
        slave.doStep(currentCommunicationPoint=0.01, communicationStepSize=0.01)  # the run could go on
        assert slave.getInteger([vr["cmd_step"]]) == [1]  # the step k = 1, as if nothing had come between


@pytest.mark.parametrize("garbage", [math.nan, math.inf, -math.inf, 1e12])
def test_garbage_in_every_input_keeps_commands_inside_the_hard_bounds(project_fmus, garbage):
    bounds = np.asarray(THETA_MAX_RAD)
    with controller(project_fmus, theta_dot_max=10.0, theta_ddot_max=10.0) as (slave, vr, theta0):
        inputs = [vr[s.name] for s in CONTROLLER_INPUTS]
        clean = list(theta0) + [0.0] * (len(inputs) - len(theta0))
        statuses = []
        t = 0.0
        for k, victim in enumerate(list(range(len(inputs))) + ["all"]):
            values = list(clean)
            if victim == "all":
                values = [garbage] * len(inputs)
            else:
                values[victim] = garbage
            slave.setReal(inputs, values)
            slave.doStep(currentCommunicationPoint=k * 0.01, communicationStepSize=0.01)
            theta, theta_dot, theta_ddot = _commands(slave, vr)
            assert np.all(np.isfinite(theta)) and np.all(np.abs(theta) <= bounds + 1e-9)
            assert np.all(np.abs(theta_dot) <= 10.0 + 1e-9)
            assert np.all(np.abs(theta_ddot) <= 10.0 + 1e-9)
            statuses.append(slave.getInteger([vr["status"]])[0])
            t += 0.01
        # A garbage position or velocity is never reported as a clean solve.
        assert all(s != 0 for s in statuses[:10]) and statuses[-1] != 0


def test_the_fmu_ships_its_controller_core_and_needs_no_compiler(project_fmus, tmp_path):
    with zipfile.ZipFile(project_fmus / "TendonMpc.fmu") as zf:
        shipped = sorted(n for n in zf.namelist() if n.startswith("resources/fmu_controller/compiled/"))
        zf.extractall(tmp_path / "fmu")
    core = "resources/fmu_controller/compiled/core/"
    assert shipped == [core + name for name in ("build_inputs.sha256", "libtendon_mpc_core.so", "nm_config_table.h",
                                                "nm_constants.h", "nm_core.h", "nm_types.h")]
    probe = ("from fmu_controller.core_binding import load_library\n"
             "print(repr(str(load_library().path)))")
    env = {"PATH": str(Path(sys.executable).parent), "PYTHONPATH": str(tmp_path / "fmu" / "resources"),
           "HOME": str(tmp_path)}  # no cc, no gcc on this PATH
    done = subprocess.run([sys.executable, "-c", probe], env=env, cwd=tmp_path, capture_output=True, text=True,
                          timeout=120)  # cwd: python -c imports from it first, and the repo has its own copy
    assert done.returncode == 0, done.stderr
    bundled = tmp_path / "fmu" / "resources" / "fmu_controller" / "compiled"
    assert Path(ast.literal_eval(done.stdout.strip())) == bundled / "core" / "libtendon_mpc_core.so"
    # the shipped library is not code of its own: the extracted package digests as the manifest says,
    # so the shared-interpreter conflict check accepts a process that imported it from the FMU
    manifest = read_bundle_manifest(project_fmus / "TendonMpc.fmu")
    assert tree_digest(bundled.parent) == manifest.modules["fmu_controller"] == tree_digest(REPO_ROOT / "fmu_controller")


def test_without_a_valid_state_it_sends_no_command_and_waits(project_fmus):
    with controller(project_fmus) as (slave, vr, theta0):
        flag = lambda name: bool(slave.getBoolean([vr[name]])[0])  # noqa: E731
        assert flag("cmd_valid") is False  # nothing commanded before the first step
        held = _commands(slave, vr)[0]
        np.testing.assert_allclose(held, theta0)  # the measured position, never zero
        slave.setReal([vr[f"theta_{m}"] for m in MOTOR_NAMES], [0.0] * len(MOTOR_NAMES))  # a zero-started master
        slave.setBoolean([vr["state_valid"]], [False])
        for k in range(3):
            slave.doStep(currentCommunicationPoint=k * 0.01, communicationStepSize=0.01)
            assert flag("cmd_valid") is False and slave.getReal([vr["xi"]]) == [0.0]
            np.testing.assert_array_equal(_commands(slave, vr)[0], held)
        slave.setReal([vr[f"theta_{m}"] for m in MOTOR_NAMES], list(theta0))
        slave.setBoolean([vr["state_valid"]], [True])
        slave.doStep(currentCommunicationPoint=0.03, communicationStepSize=0.01)
        assert flag("cmd_valid") is True and slave.getReal([vr["xi"]])[0] > 0.0
        assert slave.getInteger([vr["status"]]) == [0] and slave.getInteger([vr["fallback_count"]]) == [0]


def test_closed_loop_with_the_plant_fmu_tracks_and_holds_the_bounds(project_fmus, tmp_path):
    """One second of Table II test 1 through the master: the guarantee and a sane error."""
    from cosim.paper.tracking_report import report_for_run

    system = load_system(system_path(1), fmu_dir=project_fmus, stop_time_s=1.0)
    result = run_system(system, tmp_path)
    assert result.status == "completed"
    summary = report_for_run(system, tmp_path, result.status).summary
    assert summary["violations"]["theta"] == 0
    assert summary["violations"]["theta_dot"] == 0
    assert summary["violations"]["theta_ddot"] == 0
    assert max(summary["err_max_mm"]) < 2.0
    assert summary["steps"] == 100


def test_the_streamed_plan_brake_decel_and_cmd_step_are_written(project_fmus):
    from fmu_controller import safety
    from fmu_controller.mpc_config import MpcConfig
    from plant_models.contract import PLAN_POINTS, plan_theta_dot_name, plan_theta_name

    bounds = safety.MotionBounds.from_config(MpcConfig(theta_dot_max_rad_s=10.0, theta_ddot_max_rad_s2=7.5))
    with controller(project_fmus, theta_dot_max=10.0, theta_ddot_max=7.5) as (slave, vr, theta0):
        assert slave.getReal([vr["brake_decel"]]) == [7.5]
        theta, theta_dot = np.array(theta0), np.zeros(5)
        for k in range(30):
            slave.setReal([vr[f"theta_{m}"] for m in MOTOR_NAMES], list(theta))
            slave.setReal([vr[f"theta_dot_{m}"] for m in MOTOR_NAMES], list(theta_dot))
            slave.setInteger([vr["applied_step"], vr["applied_point"]], [k - 1, 0])  # a lock-step plant
            slave.doStep(currentCommunicationPoint=k * 0.01, communicationStepSize=0.01)
            assert slave.getInteger([vr["cmd_step"], vr["fault"]]) == [k, 0]
            points = [_commands(slave, vr)[:2]]
            points += [(np.array(slave.getReal([vr[plan_theta_name(m, j)] for m in MOTOR_NAMES])),
                        np.array(slave.getReal([vr[plan_theta_dot_name(m, j)] for m in MOTOR_NAMES])))
                       for j in range(1, PLAN_POINTS)]
            for pt, pv in points:
                assert safety.violation(bounds, pt, pv) <= 1e-9
            theta, theta_dot = points[0]
        # a plan, not a repeated command: the later points run ahead along the path
        assert np.max(np.abs(points[-1][0] - points[0][0])) > 1e-3
        assert slave.getString([vr["fault_reason"]]) == [b""] and not slave.getBoolean([vr["halted"]])[0]


def test_an_echo_naming_no_plan_latches_a_supervised_stop_with_its_reason(project_fmus):
    with controller(project_fmus) as (slave, vr, theta0):
        theta = list(theta0)
        for k in range(40):
            slave.setReal([vr[f"theta_{m}"] for m in MOTOR_NAMES], theta)
            slave.setInteger([vr["applied_step"], vr["applied_point"]], [k - 1 if k < 5 else -5, 0])
            slave.doStep(currentCommunicationPoint=k * 0.01, communicationStepSize=0.01)
            theta = list(_commands(slave, vr)[0])
            if k == 5:
                assert slave.getInteger([vr["fault"], vr["status"]]) == [4, 6]
                reason = slave.getString([vr["fault_reason"]])[0].decode()
                assert "plan step -5" in reason and reason.endswith("at t = 0.05 s")
        assert slave.getInteger([vr["status"]]) == [6] and slave.getBoolean([vr["halted"]]) == [True]
        assert np.all(_commands(slave, vr)[1] == 0.0)


def _first_steps(fmu_dir: str, exchange: bool) -> dict:
    """In a spawned child: the plant and the controller initialized as an importer does, the
    controller's inputs left at their start (0) through initialization; then either one exchange
    of every connection (OMSimulator) or every input 0/false (fmpy.ssp's Jacobi master); then two
    steps, the second after a real exchange. What each side did, per step."""
    import tempfile

    from plant_models.contract import PLANT_INPUTS, PLANT_OUTPUTS

    def load(name: str):
        path = str(Path(fmu_dir) / f"{name}.fmu")
        md = read_model_description(path)
        slave = FMU2Slave(guid=md.guid, unzipDirectory=extract(path, tempfile.mkdtemp()), modelIdentifier=name,
                          instanceName=name)
        slave.instantiate(loggingOn=False)
        slave.setupExperiment(startTime=0.0)
        slave.enterInitializationMode()
        return slave, {v.name: (v.valueReference, v.type) for v in md.modelVariables}

    def get(slave, vr, name):
        ref, typ = vr[name]
        return {"Real": slave.getReal, "Integer": slave.getInteger, "Boolean": slave.getBoolean}[typ]([ref])[0]

    def put(slave, vr, name, value):
        ref, typ = vr[name]
        {"Real": slave.setReal, "Integer": slave.setInteger, "Boolean": slave.setBoolean}[typ]([ref], [value])

    theta0 = start_posture_rad()
    plant, pvr = load("MicroIgesPlant")
    for m, value in zip(MOTOR_NAMES, theta0):
        put(plant, pvr, f"theta0_{m}", value)
    plant.exitInitializationMode()
    ctl, cvr = load("TendonMpc")
    ctl.exitInitializationMode()
    to_controller = [s.name for s in PLANT_OUTPUTS]  # theta, theta_dot, tau, the echo, state_valid
    to_plant = [s.name for s in PLANT_INPUTS]  # the command, the plan, brake_decel, cmd_step, cmd_valid
    steps = []
    for k in range(2):
        if exchange or k > 0:
            for name in to_controller:
                put(ctl, cvr, name, get(plant, pvr, name))
            for name in to_plant:
                put(plant, pvr, name, get(ctl, cvr, name))
        else:  # what a Jacobi master delivers before any exchange
            for name in to_controller:
                put(ctl, cvr, name, {"Real": 0.0, "Integer": 0, "Boolean": False}[cvr[name][1]])
            for name in to_plant:
                put(plant, pvr, name, {"Real": 0.0, "Integer": 0, "Boolean": False}[pvr[name][1]])
        held = [get(ctl, cvr, f"theta_cmd_{m}") for m in MOTOR_NAMES]
        ctl.doStep(currentCommunicationPoint=k * 0.01, communicationStepSize=0.01)
        plant.doStep(currentCommunicationPoint=k * 0.01, communicationStepSize=0.01)
        steps.append({"cmd_valid": bool(get(ctl, cvr, "cmd_valid")), "status": get(ctl, cvr, "status"),
                      "iterations": get(ctl, cvr, "iterations"), "xi": get(ctl, cvr, "xi"), "held": held,
                      "theta_cmd": [get(ctl, cvr, f"theta_cmd_{m}") for m in MOTOR_NAMES],
                      "plant_theta": [get(plant, pvr, f"theta_{m}") for m in MOTOR_NAMES]})
    return {"theta0": list(theta0), "steps": steps}


@pytest.mark.parametrize("exchange", [True, False], ids=["one exchange after initialization", "Jacobi zeros"])
def test_the_first_step_plans_after_an_exchange_and_holds_before_one(project_fmus, exchange):
    """docs/plant-interface.md, "Initialization": an importer that exchanges outputs to inputs once
    after initialization gives the controller theta0 with state_valid true, so its first step is a
    real MPC step; one that does not (every input 0/false) gets a step with no command, the plant
    holding at theta0, and the plan one step later. Both runs stay where the robot stands."""
    from cosim.core.isolation import run_in_subprocess

    run = run_in_subprocess(_first_steps, str(project_fmus), exchange)
    theta0, (first, second) = np.array(run["theta0"]), run["steps"]
    planned = [first, second] if exchange else [second]
    for step in planned:  # a real MPC step: solved, the path advanced, the command moved
        assert step["cmd_valid"] is True and step["status"] == 0 and step["iterations"] >= 1 and step["xi"] > 0.0
        assert not np.allclose(step["theta_cmd"], step["held"], atol=1e-9, rtol=0.0)
    if not exchange:  # no state, no command: nothing planned, nothing advanced
        assert first["cmd_valid"] is False and first["xi"] == 0.0
        np.testing.assert_array_equal(first["theta_cmd"], first["held"])
    np.testing.assert_allclose(first["plant_theta"], theta0, atol=1e-3)  # held (cmd_valid false), never 0 rad
    np.testing.assert_allclose(np.array(second["plant_theta"]) - theta0, 0.0, atol=0.05)
