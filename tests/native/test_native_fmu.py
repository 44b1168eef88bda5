"""TendonMpcNative.fmu: its FMI layer against the Python FMU's, its modelDescription against
TendonMpc.fmu's, its binary's dependencies, and runs in fmpy and in our C host.

The FMI layer (nm_fmi2*.c) is first checked alone, linked with the stand-ins of
tests/native/stubs_fmi2.c (simple known numbers), so every output's place, every refusal's
message and status, and the rejection can be compared with what tendon_mpc_fmu.py and
plant_models.fixed_step give. The FMU itself is the session's (tests/conftest.py, built beside the
Python FMUs as ``cosim build`` does).
"""

from __future__ import annotations

import math
import os
import re
import shutil
import subprocess
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np
import pytest

from tests.native.native_lib import NATIVE_DIR, compiler

STUBS = Path(__file__).with_name("stubs_fmi2.c")
ALL_STUBS = ("-DNM_STUB_CONFIG", "-DNM_STUB_TORQUE", "-DNM_STUB_PATH", "-DNM_STUB_CONTROLLER")
LAYER = [NATIVE_DIR / "nm_fmi2.c", NATIVE_DIR / "nm_fmi2_values.c", NATIVE_DIR / "nm_fmi_instance.c",
         NATIVE_DIR / "nm_fmi_values.c", NATIVE_DIR / "nm_text.c",
         NATIVE_DIR.parents[1] / "cosim" / "packaging" / "fmu_binary" / "fmi2_common.c"]


def _fmi_headers() -> Path:
    import fmpy

    return Path(fmpy.__file__).with_name("c-code")


def _unzip_with(tmp: Path, library: Path) -> Path:
    """A directory laid out as the FMU unpacked: modelDescription, ``library`` as the binary, the model."""
    from cosim.packaging.native_fmu import MODEL_FILE, NAME
    from cosim.packaging.native_model_description import model_description
    from fmu_controller import controller_spec as spec
    from plant_models.variable_spec import units_of

    from cosim.packaging.fmu_binary import GUID_FILE

    xml, guid = model_description(spec.VARIABLES, units_of(spec.VARIABLES), spec.output_dependencies(),
                                  model_identifier=NAME, description="d", author="a", sources_digest="test")
    (tmp / "binaries" / "linux64").mkdir(parents=True)
    (tmp / "resources").mkdir()
    (tmp / "modelDescription.xml").write_bytes(xml)
    (tmp / GUID_FILE).write_text(guid + "\n")
    shutil.copy(library, tmp / "binaries" / "linux64" / f"{NAME}.so")
    shutil.copy(MODEL_FILE, tmp / "resources" / MODEL_FILE.name)
    return tmp


@pytest.fixture(scope="module")
def layer_dir(tmp_path_factory):
    """The FMI layer linked with every stand-in, unpacked as an FMU."""
    from cosim.packaging.native_fmu import write_headers

    tmp = tmp_path_factory.mktemp("fmi2_layer")
    write_headers(tmp)
    lib = tmp / "layer.so"
    cmd = [compiler(), "-O2", "-std=c99", "-D_POSIX_C_SOURCE=200809L", "-Wall", "-Werror", "-fPIC", "-shared",
           "-Wl,-z,defs", *ALL_STUBS, f"-I{NATIVE_DIR}", f"-I{tmp}", f"-I{_fmi_headers()}", f"-I{LAYER[-1].parent}",
           *map(str, LAYER), str(STUBS), "-o", str(lib), "-lm"]
    done = subprocess.run(cmd, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return _unzip_with(tmp / "fmu", lib)


class Slave:
    """An fmpy FMU2Slave over an unpacked FMU, with its log kept and statuses returned, not raised."""

    def __init__(self, unzip: Path, name: str = "c", guid: str | None = None, instantiate: bool = True):
        from fmpy import read_model_description
        from fmpy.fmi2 import FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE

        md = read_model_description(str(unzip / "modelDescription.xml"))
        self.vars = {v.name: v for v in md.modelVariables}
        self.log: list[tuple[int, str, str]] = []

        def logger(_env, _name, status, category, message):
            self.log.append((status, category.decode(), message.decode()))

        self._logger = fmi2CallbackLoggerTYPE(logger)
        self._callbacks = fmi2CallbackFunctions()
        self._callbacks.logger = self._logger
        self.fmu = FMU2Slave(guid=md.guid if guid is None else guid, unzipDirectory=str(unzip),
                             modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
        if instantiate:
            self.fmu.instantiate(callbacks=self._callbacks, loggingOn=True)

    def instantiate(self) -> bool:
        """fmi2Instantiate; False when it returned NULL (the log says why)."""
        try:
            self.fmu.instantiate(callbacks=self._callbacks, loggingOn=True)
        except Exception as exc:  # fmpy raises a bare Exception for a NULL instance
            assert "Failed to instantiate" in str(exc), exc
            return False
        return True

    def status(self, call, *args) -> int:
        from fmpy.fmi1 import FMICallException

        try:
            call(*args)
            return 0
        except FMICallException as exc:
            return int(re.search(r"status (\d)", str(exc)).group(1))

    def set(self, **values) -> None:
        for name, value in values.items():
            v = self.vars[name]
            {"Real": self.fmu.setReal, "Integer": self.fmu.setInteger, "Boolean": self.fmu.setBoolean,
             "String": self.fmu.setString}[v.type]([v.valueReference], [value])

    def get(self, name):
        v = self.vars[name]
        value = {"Real": self.fmu.getReal, "Integer": self.fmu.getInteger, "Boolean": self.fmu.getBoolean,
                 "String": self.fmu.getString}[v.type]([v.valueReference])[0]
        if v.type == "Boolean":  # fmpy gives fmi2Boolean as an int
            assert value in (0, 1), (name, value)
            return bool(value)
        return value

    def init(self) -> int:
        self.fmu.setupExperiment(startTime=0.0)
        self.fmu.enterInitializationMode()
        return self.status(self.fmu.exitInitializationMode)

    def free(self) -> None:
        self.fmu.terminate()
        self.fmu.freeInstance()


def _python_start(v):
    from cosim.packaging.native_variable_table import initial_values
    from fmu_controller.controller_spec import VARIABLES

    return initial_values(VARIABLES)[v]


def test_start_values_are_the_python_slaves(layer_dir):
    """Every variable reads, before initialization, what TendonMpc.__init__ gives it."""
    from fmu_controller.controller_spec import VARIABLES
    from fmu_controller.tendon_mpc_fmu import TendonMpc

    py = TendonMpc(instance_name="p", resources=str(layer_dir / "resources"))
    getters = {"Real": py.get_real, "Integer": py.get_integer, "Boolean": py.get_boolean, "String": py.get_string}
    s = Slave(layer_dir)
    try:
        for vr, v in enumerate(VARIABLES):
            assert s.vars[v.name].valueReference == vr
            got, want = s.get(v.name), getters[v.type]([vr])[0]
            if v.type == "String":
                got = got.decode() if isinstance(got, bytes) else got
            assert got == want and type(got) is type(want), v.name
    finally:
        s.free()


def test_outputs_land_where_the_python_slave_writes_them(layer_dir):
    """Initialization holds the clipped measured position; each step writes the stand-in's numbers
    into the outputs do_step writes them to (fallback_count, the fault logged once)."""
    from plant_models.contract import PLAN_POINTS
    from plant_models.params import MOTOR_NAMES, TORQUE_NAMES

    s = Slave(layer_dir)
    try:
        theta0 = [0.5, -100.0, 2.0, 100.0, -0.25]
        s.set(**{f"theta_{m}": x for m, x in zip(MOTOR_NAMES, theta0)})
        assert s.init() == 0
        tmax = np.array([_python_start(f"theta_max_{m}") for m in MOTOR_NAMES])
        held = np.clip(theta0, -tmax, tmax)
        assert [s.get(f"theta_cmd_{m}") for m in MOTOR_NAMES] == list(held)
        assert [s.get(f"plan_theta_{m}_{PLAN_POINTS - 1}") for m in MOTOR_NAMES] == list(held)
        assert s.get("brake_decel") == 42.5 and s.get("p_ref_z") == 0.0 and s.get("cmd_valid") is False
        fallbacks, warnings = 0, 0
        rng = np.random.default_rng(3)
        for k in range(10):
            theta, vel, tau = rng.normal(size=5), rng.normal(size=5), rng.normal(size=6)
            valid = k != 2
            s.set(**{f"theta_{m}": x for m, x in zip(MOTOR_NAMES, theta)},
                  **{f"theta_dot_{m}": x for m, x in zip(MOTOR_NAMES, vel)},
                  **{f"tau_{m}": x for m, x in zip(TORQUE_NAMES, tau)},
                  state_valid=valid, applied_step=k - 1, applied_point=k % 3)
            before = [s.get(f"theta_cmd_{m}") for m in MOTOR_NAMES]
            assert s.status(s.fmu.doStep, k * 0.01, 0.01) == 0
            cmd = theta + k / 1000.0 + np.arange(5) / 10.0
            if valid:
                assert [s.get(f"theta_cmd_{m}") for m in MOTOR_NAMES] == list(cmd)
                assert [s.get(f"theta_dot_cmd_{m}") for m in MOTOR_NAMES] == list(vel * 2.0 + np.arange(5))
                assert [s.get(f"theta_ddot_cmd_{m}") for m in MOTOR_NAMES] == list(-vel + 0.5 * np.arange(5))
                for j in (1, 7, PLAN_POINTS - 1):
                    assert [s.get(f"plan_theta_{m}_{j}") for m in MOTOR_NAMES] == list(cmd + j)
                    assert [s.get(f"plan_theta_dot_{m}_{j}") for m in MOTOR_NAMES] == list(vel * 2.0 + np.arange(5) - j)
            else:
                assert [s.get(f"theta_cmd_{m}") for m in MOTOR_NAMES] == before
            assert s.get("cmd_valid") is valid
            assert [s.get(f"tau_pred_{m}") for m in TORQUE_NAMES] == list(tau * 3.0 + k % 3)
            assert (s.get("s"), s.get("slack_max"), s.get("lin_err_max")) == (0.25 + k, 1.5 * k, 2.5 * k)
            assert (s.get("solve_time"), s.get("qp_time")) == (1e3 * (0.002 * k), 1e3 * (0.001 * k))
            xi, xi_meas = 0.001 * k, 0.0005 * k + (k - 1)
            assert [s.get(f"p_ref_{a}") for a in "xyz"] == [xi, 2 * xi, 3 * xi] and s.get("xi") == xi
            assert [s.get(f"p_ref_meas_{a}") for a in "xyz"] == [xi_meas, 2 * xi_meas, 3 * xi_meas]
            fallbacks += (k % 4 == 3) and valid
            assert (s.get("cmd_step"), s.get("status"), s.get("iterations")) == (k, 3 if k % 4 == 3 else 0, k % 5)
            assert s.get("fallback_count") == fallbacks
            assert s.get("fault") == (3 if k >= 6 else 0) and s.get("halted") is (k >= 8)
            reason = f"torque 95% at t = {k}" if k >= 6 else ""
            assert s.get("fault_reason") == reason.encode()
            warnings = [m for st, _, m in s.log if st == 1]
        # once, with '%' doubled for the printf-style logger (as TendonMpc.log escapes it)
        assert warnings == ["supervised stop: torque 95%% at t = 6"]
    finally:
        s.free()


def _expected_refusal(ready, reason, t, h):
    from plant_models.fixed_step import refuse_step

    r = refuse_step(ready=ready, reason=reason, current_time=t, step_size=h, step_name="the controller's fixed step")
    if r is None:
        return None
    if r.taken:
        return 0, 0, r.message.replace("%", "%%")
    # plant_models.fmi_failure.refused_step raises: fmi2Error, the message after the method's name
    return 3, 3, f"do_step: {r.message}".replace("%", "%%")


@pytest.mark.parametrize("rejected", [False, True])
def test_refused_steps_say_what_refuse_step_says(layer_dir, rejected):
    """Status and message of every refused step as the Python FMU gives them (fmi2Error, the message
    logged after "do_step: "; a no-op step fmi2OK); the floats printed as Python's repr."""
    s = Slave(layer_dir)
    try:
        if rejected:
            s.set(N=0)
            assert s.init() == 3
            reason = "TendonMpc initialization rejected: parameter N: expected an integer >= 1, got 0"
            assert s.log[-1] == (3, "logStatusError", f"exit_initialization_mode: {reason}")
        else:
            assert s.init() == 0
            reason = "TendonMpc is not initialized"
        rng = np.random.default_rng(11)
        times = [0.0, -0.0, 0.01, 1e-5, 1e-4, 123.456, 1e16, 9.999999999999999e15, 5e-324, 1.7976931348623157e308,
                 math.inf, -math.inf, math.nan, *rng.uniform(-1e3, 1e3, 20), *10.0 ** rng.uniform(-20, 20, 20)]
        sizes = [0.0, 1e-11, 1.0000000000000001e-11, 2e-11, 0.01 * (1 + 2e-9), 0.01 * (1 - 0.5e-9), 0.02, -0.01,
                 math.nan, math.inf, *rng.uniform(0, 0.02, 10)]
        for t in times:
            for h in sizes:
                want = _expected_refusal(not rejected, reason, float(t), float(h))
                if want is None:
                    continue
                n = len(s.log)
                assert s.status(s.fmu.doStep, float(t), float(h)) == want[0], (t, h)
                assert s.log[n:] == [(want[1], {0: "logAll", 3: "logStatusError"}[want[1]], want[2])], (t, h)
    finally:
        s.free()


def test_rejected_model_file_and_reset(layer_dir):
    """A model file that cannot be read is named as the parameter; reset starts afresh."""
    s = Slave(layer_dir)
    try:
        s.set(model_file="/no/such/model%.npz")
        assert s.init() == 3
        assert s.log[-1][2] == ("exit_initialization_mode: TendonMpc initialization rejected: parameter model_file: "
                                "cannot read torque model /no/such/model%%.npz")
        assert s.status(s.fmu.reset) == 0
        assert s.get("model_file") == b"" and s.init() == 0
        assert s.status(s.fmu.doStep, 0.0, 0.01) == 0
    finally:
        s.free()


def test_wrong_types_and_outputs_are_refused(layer_dir):
    from fmpy.fmi1 import FMICallException

    s = Slave(layer_dir)
    try:
        with pytest.raises(FMICallException):
            s.fmu.setReal([s.vars["theta_cmd_R"].valueReference], [1.0])   # an output
        with pytest.raises(FMICallException):
            s.fmu.getInteger([s.vars["theta_R"].valueReference])            # a Real
        with pytest.raises(FMICallException):
            s.fmu.getReal([100000])
        assert s.get("theta_cmd_R") == 0.0
    finally:
        s.free()


# --- the built FMU --------------------------------------------------------------------------------


def _md(fmu: Path) -> ET.Element:
    with zipfile.ZipFile(fmu) as zf:
        return ET.fromstring(zf.read("modelDescription.xml"))


def test_validates(native_fmu):
    from cosim.packaging.fmu_build import validate

    assert validate(native_fmu) == []


def test_model_description_is_the_python_fmus(native_fmu, project_fmus):
    native, python = _md(native_fmu), _md(project_fmus / "TendonMpc.fmu")
    for tag in ("ModelVariables", "ModelStructure", "UnitDefinitions", "TypeDefinitions", "DefaultExperiment"):
        assert ET.tostring(native.find(tag)) == ET.tostring(python.find(tag)), tag
    a, b = dict(native.find("CoSimulation").attrib), dict(python.find("CoSimulation").attrib)
    assert (a.pop("modelIdentifier"), b.pop("modelIdentifier")) == ("TendonMpcNative", "TendonMpc")
    assert (a.pop("needsExecutionTool"), b.pop("needsExecutionTool")) == ("false", "true")  # no Python needed
    assert a == b
    assert native.get("guid") != python.get("guid")


def test_guid_is_stable_across_builds(native_fmu, tmp_path):
    from cosim.packaging.native_fmu import build_native_fmu

    again = build_native_fmu(tmp_path, platforms=["linux64"])  # the GUID names the sources, not the platforms
    assert _md(again.path).get("guid") == _md(native_fmu).get("guid")


def test_every_binary_needs_only_libc_and_libm_and_exports_only_fmi2(native_fmu, tmp_path):
    from cosim.packaging.binary_check import check_binary, exported_functions
    from cosim.packaging.platforms import PLATFORMS

    with zipfile.ZipFile(native_fmu) as zf:
        zf.extractall(tmp_path)
    exports = {}
    for target in PLATFORMS.values():
        lib = tmp_path / "binaries" / target.fmi2_folder / f"TendonMpcNative{target.library_suffix}"
        if not lib.is_file():
            continue
        names = check_binary(lib, target, label="test")
        assert any(n.lower().startswith("msvcrt" if target.windows else "libc.so") for n in names), names
        exports[target.name] = sorted(exported_functions(lib, target))
    assert "linux64" in exports
    done = subprocess.run(["nm", "-D", "--defined-only", str(tmp_path / "binaries" / "linux64" / "TendonMpcNative.so")],
                          capture_output=True, text=True)
    assert sorted(line.split()[-1] for line in done.stdout.splitlines()) == exports["linux64"]
    assert all(e == exports["linux64"] for e in exports.values()), exports  # the same functions everywhere


def test_rejected_horizon_names_the_parameter(native_fmu, tmp_path):
    with zipfile.ZipFile(native_fmu) as zf:
        zf.extractall(tmp_path)
    s = Slave(tmp_path)
    try:
        s.set(N=0)
        assert s.init() == 3
        assert "TendonMpc initialization rejected: parameter N" in s.log[-1][2]
    finally:
        s.free()


def test_c_host_runs_it_without_python(native_fmu, tmp_path):
    from cosim.tools.c_host import HostPlan, extract_fmu, run_host

    fmu = extract_fmu(native_fmu, "controller", tmp_path)
    plan = HostPlan(fmus=[fmu], steps=50, starts=[("controller", "theta_e1", 0.1)],
                    outputs=[("controller", "theta_cmd_R"), ("controller", "xi")])
    env = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", "PYTHONPATH")}
    run = run_host(plan, tmp_path / "run", env=env)
    assert run.returncode == 0, run.log
    assert len(run.outputs_csv.read_text().splitlines()) >= 50


def test_closed_loop_with_the_plant_keeps_commands_in_bounds(native_fmu, project_fmus, tmp_path):
    """2 s of test 2 (systems/test2.toml), the native controller and the plant FMU stepped by fmpy."""
    import tomllib

    from plant_models.params import MOTOR_NAMES

    system = tomllib.loads((Path(__file__).resolve().parents[2] / "systems" / "test2.toml").read_text())
    dirs = {}
    for name, fmu in (("controller", native_fmu), ("plant", project_fmus / "MicroIgesPlant.fmu")):
        with zipfile.ZipFile(fmu) as zf:
            zf.extractall(tmp_path / name)
        dirs[name] = tmp_path / name
    ctl, plant = Slave(dirs["controller"], "controller"), Slave(dirs["plant"], "plant")
    try:
        ctl.set(**system["components"]["controller"]["parameters"])
        plant.set(**system["components"]["plant"]["parameters"])
        c_out = [n for n, v in ctl.vars.items() if v.causality == "output" and n in plant.vars
                 and plant.vars[n].causality == "input"]
        p_out = [n for n, v in plant.vars.items() if v.causality == "output" and n in ctl.vars
                 and ctl.vars[n].causality == "input"]
        assert plant.init() == 0 and ctl.init() == 0
        tmax = np.array([ctl.get(f"theta_max_{m}") for m in MOTOR_NAMES])
        vmax = ctl.get("theta_dot_max")
        for k in range(200):  # Gauss-Seidel, controller first (the system's order)
            ctl.set(**{n: plant.get(n) for n in p_out})
            assert ctl.status(ctl.fmu.doStep, k * 0.01, 0.01) == 0
            plant.set(**{n: ctl.get(n) for n in c_out})
            assert plant.status(plant.fmu.doStep, k * 0.01, 0.01) == 0
            if ctl.get("cmd_valid"):
                theta = np.array([ctl.get(f"theta_cmd_{m}") for m in MOTOR_NAMES])
                vel = np.array([ctl.get(f"theta_dot_cmd_{m}") for m in MOTOR_NAMES])
                assert np.all(np.abs(theta) <= tmax + 1e-9) and np.all(np.abs(vel) <= vmax + 1e-9), k
        assert ctl.get("xi") > 0.0 and ctl.get("fault") == 0
    finally:
        ctl.free()
        plant.free()
