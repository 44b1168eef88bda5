"""FMI compatibility information for the FMUs we ship: ``python -m cosim cross-check --out DIR``.

Writes the layout of the FMI cross-check ("compatibility information") format that fmpy's
``fmpy.cross_check.validate_vendor_repo`` checks::

    DIR/fmus/<FMI version>/cs/<platform>/tendon-mpc-cosim/<version>/<Model>/
        <Model>.fmu  <Model>_in.csv  <Model>_ref.csv  <Model>_ref.opt  ReadMe.md  LICENSE.txt

for TendonMpc.fmu, TendonMpcNative.fmu and MicroIgesPlant.fmu (FMI 2.0, ``linux64``) and
TendonMpcNative3.fmu (FMI 3.0, ``x86_64-linux``), each one present in the FMU folder.
HilAdapter.fmu is left out (:data:`NOT_CROSS_CHECKED`: alone, without a robot on its link, it
can only fail its initialization).

Where the numbers come from. The format runs each FMU alone, at its default parameters, on the
inputs of ``_in.csv``. So a short closed loop of Table II test 2's wiring is run first by our
master (:func:`closed_loop`), once per role, with the FMU of that role at its defaults:

- the controllers' inputs come from a loop of the controller at its defaults with the plant
  started at rest at the path's first posture (test 2's ``theta0_*``);
- the plant's from a loop of the plant at its defaults (at rest at theta = 0) with the controller's
  supervisor off (else the 15 mm start error stops the loop in its first step).

Then each FMU alone is simulated by fmpy (``simulate_fmu``, fixed step 0.01 s, the inputs of
``_in.csv`` at each communication point, the controller's row t_k, the plant's row t_k+1: the
Gauss–Seidel order) into ``_ref.csv``; every FMU runs in a child process. Its reference therefore
equals the closed loop's values of that FMU from the first step on (the test checks it; at t = 0 a
controller alone holds the first input row, the loop's the plant's outputs from before the plant's
initialization), and the native FMUs' the Python one's. Not in ``_ref.csv``: String outputs, and
``solve_time``/``qp_time`` (wall-clock times). FMI 3.0 files write an array as one column of
space-separated values, as fmusim reads and writes them.
"""

from __future__ import annotations

import logging
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from cosim.core.errors import ConfigError
from cosim.core.paths import DEFAULT_FMU_DIR

log = logging.getLogger(__name__)

TOOL = "tendon-mpc-cosim"
STEP_S = 0.01
#: Outputs timed on the wall clock: not reproducible, so not in a reference.
TIMED_OUTPUTS = ("solve_time", "qp_time")
#: The largest FMU the format accepts (bytes), and its other files.
MAX_FMU_BYTES = 10e6
MAX_FILE_BYTES = 1e6
#: test 2's start posture (systems/test2.toml): the path's first posture, at rest.
_PATH_START = {"theta0_e1": 3.646162975, "theta0_W": 40.553095396}


@dataclass(frozen=True, kw_only=True)
class Model:
    """One FMU as the format lists it."""

    name: str
    fmi_version: str
    platform: str
    role: str  #: "controller" or "plant": which closed loop gives its inputs
    note: str = ""


MODELS: tuple[Model, ...] = (
    Model(name="TendonMpc", fmi_version="2.0", platform="linux64", role="controller",
          note="A Python FMU (pythonfmu layout, our FMI 2.0 library): the host needs Python 3.11 with numpy and "
               "casadi (needsExecutionTool=\"true\"); it runs on x86-64 Linux only."),
    Model(name="TendonMpcNative", fmi_version="2.0", platform="linux64", role="controller",
          note="The same controller compiled to C: needs only libc and libm."),
    Model(name="TendonMpcNative3", fmi_version="3.0", platform="x86_64-linux", role="controller",
          note="The same controller compiled to C, FMI 3.0: the per-motor signals, the torques, the reference "
               "point and the streamed plan are arrays (their elements: each array's annotation)."),
    Model(name="MicroIgesPlant", fmi_version="2.0", platform="linux64", role="plant",
          note="A Python FMU (pythonfmu layout, our FMI 2.0 library): the host needs Python 3.11 with numpy; it "
               "runs on x86-64 Linux only."),
)
NOT_CROSS_CHECKED: dict[str, str] = {
    "HilAdapter": "it talks to a robot (driver or emulator) over UDP: alone it fails its initialization, so no "
                  "reference of it would show what it does",
}


@dataclass
class CrossCheckResult:
    """What :func:`write_cross_check` wrote: one folder per model, and the models it left out (why)."""

    folders: dict[str, Path] = field(default_factory=dict)
    left_out: dict[str, str] = field(default_factory=dict)
    #: role -> the closed loop's columns its inputs came from (the references equal its values)
    loops: dict[str, dict[str, Any]] = field(default_factory=dict)


def tool_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(TOOL)
    except PackageNotFoundError:
        return "0.0.0"


def closed_loop(fmu_dir: Path, controller_fmu: str, role: str, stop_time_s: float, out: Path) -> dict[str, Any]:
    """Test 2's wiring for ``stop_time_s`` with the ``role`` FMU at its defaults (see the module
    docstring): ``{column: values}`` of the trajectory. Run it in a child process."""
    import tomllib

    from cosim.core.master import run_system
    from cosim.core.system import load_system
    from cosim.paper.scenarios import system_path
    from cosim.paper.trajectory import read_trajectory

    doc = tomllib.loads(system_path(2).read_text())
    controller = "" if role == "controller" else "supervisor = 0\n"
    # given, so the loader sets no start posture: the controllers' loop at the path's, the plant's at 0
    plant = "".join(f"{k} = {(_PATH_START.get(k, 0.0) if role == 'controller' else 0.0)!r}\n"
                    for k in doc["components"]["plant"]["parameters"])
    text = (f'connections = [["plant.*", "controller.*"], ["controller.*", "plant.*"]]\n'
            f'[experiment]\nstop_time_s = {stop_time_s!r}\norder = ["controller", "plant"]\n'
            f'[components.controller]\nfmu = "{controller_fmu}"\n[components.controller.parameters]\n{controller}'
            f'[components.plant]\nfmu = "MicroIgesPlant.fmu"\n[components.plant.parameters]\n{plant}')
    out.mkdir(parents=True, exist_ok=True)
    (out / "system.toml").write_text(text)
    result = run_system(load_system(out / "system.toml", fmu_dir=fmu_dir), out / "run")
    trajectory = read_trajectory(result.csv_path)
    return {k: np.asarray(v) for k, v in trajectory.columns.items()}


def simulate(fmu: Path, inputs: np.ndarray, outputs: Sequence[str], stop_time_s: float) -> np.ndarray:
    """The FMU alone at its defaults on ``inputs``, into a structured array (run it in a child).

    FMI 2.0: fmpy's ``simulate_fmu``. FMI 3.0: :func:`replay_fmi3`, since fmpy 0.3.32's
    ``simulate_fmu`` stacks every Float64 input into one table and fails (``all input arrays must
    have the same shape``) on arrays of different lengths (our theta[5] and tau[6])."""
    from fmpy import read_model_description, simulate_fmu

    if read_model_description(str(fmu)).fmiVersion.startswith("3"):
        return replay_fmi3(fmu, inputs, outputs, stop_time_s)
    return simulate_fmu(str(fmu), stop_time=stop_time_s, step_size=STEP_S, output_interval=STEP_S, input=inputs,
                        output=list(outputs), validate=False)


def replay_fmi3(fmu: Path, inputs: np.ndarray, outputs: Sequence[str], stop_time_s: float) -> np.ndarray:
    """An FMI 3.0 co-simulation FMU alone, as fmpy's simulate_fmu runs an FMI 2.0 one: the inputs of
    row 0 set in initialization mode, then per step k the inputs of row k (the last row held), doStep
    (t_k, step), the outputs read at t_k+1; fmpy's FMU3Slave does each call."""
    from fmpy import extract, read_model_description
    from fmpy.fmi3 import FMU3Slave

    md = read_model_description(str(fmu))
    by_name = {v.name: v for v in md.modelVariables}
    unzip = extract(str(fmu))
    slave = FMU3Slave(guid=md.instantiationToken, unzipDirectory=unzip,
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName=md.coSimulation.modelIdentifier)

    def set_row(k: int) -> None:
        row = inputs[min(k, len(inputs) - 1)]
        for name in inputs.dtype.names[1:]:
            v = by_name[name]
            values = np.ravel(row[name]).tolist()
            getattr(slave, f"set{v.type}")([v.valueReference], values)

    def get_row() -> tuple:
        out = []
        for name in outputs:
            v = by_name[name]
            n = int(np.prod([int(d.start) for d in v.dimensions])) if v.dimensions else 1
            got = getattr(slave, f"get{v.type}")([v.valueReference], n)
            out.append(np.reshape(got, result.dtype[name].shape) if n > 1 else got[0])
        return tuple(out)

    steps = round(stop_time_s / STEP_S)
    fields = [("time", np.float64)]
    for name in outputs:
        v = by_name[name]
        shape = tuple(int(d.start) for d in v.dimensions)
        base = {"Float64": np.float64, "Int32": np.int32, "Boolean": np.bool_}[v.type]
        fields.append((name, base, shape) if shape else (name, base))
    result = np.zeros(steps + 1, dtype=fields)
    slave.instantiate(loggingOn=False)
    slave.enterInitializationMode(startTime=0.0, stopTime=stop_time_s)
    set_row(0)
    slave.exitInitializationMode()
    result[0] = (0.0, *get_row())
    for k in range(steps):
        set_row(k)
        slave.doStep(k * STEP_S, STEP_S)
        result[k + 1] = ((k + 1) * STEP_S, *get_row())
    slave.terminate()
    return result


def _grouped(interface: Any, causality: str) -> list[tuple[str, list[Any]]]:
    """``(FMU variable name, its scalars in element order)`` of ``causality``; FMI 3.0 arrays grouped."""
    groups: dict[int, list[Any]] = {}
    fmi3 = _fmi3_names(interface.path) if interface.fmi_version.startswith("3") else {}
    for v in interface.variables.values():
        if v.causality == causality:
            groups.setdefault(v.value_reference, []).append(v)
    out = []
    for scalars in groups.values():
        scalars.sort(key=lambda v: v.element)
        out.append((fmi3.get(scalars[0].value_reference, scalars[0].name), scalars))
    return out


def _fmi3_names(fmu: Path) -> dict[int, str]:
    from fmpy import read_model_description

    return {v.valueReference: v.name for v in read_model_description(str(fmu)).modelVariables}


_DTYPE = {"Real": np.float64, "Integer": np.int32, "Enumeration": np.int32, "Boolean": np.bool_}


def input_table(interface: Any, loop: Mapping[str, np.ndarray], source: str, shift: int) -> np.ndarray:
    """The FMU's inputs as fmpy takes them: a structured array, ``time`` then one field per input
    (an array's elements in one field), row k from the loop's row k + ``shift`` of ``source``'s outputs."""
    groups = _grouped(interface, "input")
    missing = [s.name for _n, scalars in groups for s in scalars if f"{source}.{s.name}" not in loop]
    if missing:
        raise ConfigError(f"cross-check: the closed loop logs no {source}.{missing[0]} for {interface.path.name}")
    rows = len(loop[f"{source}.{groups[0][1][0].name}"]) - shift
    dtype = [("time", np.float64)] + [(name, _DTYPE[s[0].type], (len(s),)) if len(s) > 1 else (name, _DTYPE[s[0].type])
                                      for name, s in groups]
    table = np.zeros(rows, dtype=dtype)
    table["time"] = np.arange(rows) * STEP_S
    for name, scalars in groups:
        values = np.stack([loop[f"{source}.{s.name}"][shift:shift + rows] for s in scalars], axis=-1)
        table[name] = values if len(scalars) > 1 else values[:, 0]
    return table


def _cell(value: Any) -> str:
    flat = np.ravel(np.asarray(value))
    return " ".join(str(int(x)) if flat.dtype.kind in "biu" else repr(float(x)) for x in flat)


def write_csv(path: Path, table: np.ndarray) -> None:
    """The format's CSV: a header of names (``time`` first), one row per sample; an array's
    values in one cell, space-separated."""
    names = table.dtype.names
    lines = [",".join(names)] + [",".join(_cell(row[n]) for n in names) for row in table]
    path.write_text("\n".join(lines) + "\n")


def _readme(model: Model, interface: Any, stop_time_s: float, controller_fmu: str) -> str:
    import fmpy

    fmi3 = interface.fmi_version.startswith("3")
    source = ("the plant at rest at test 2's start posture (theta0_e1, theta0_W as systems/test2.toml), the "
              "controller at its defaults" if model.role == "controller" else
              "the plant at its defaults (at rest, theta = 0), the controller at its defaults but supervisor = 0")
    importer = (f"fmpy {fmpy.__version__}'s FMU3Slave, call by call as fmpy's simulate_fmu runs an FMI 2.0 FMU "
                f"(simulate_fmu itself cannot take FMI 3.0 Float64 input arrays of different lengths)" if fmi3
                else f"fmpy {fmpy.__version__} (simulate_fmu)")
    same = "From the first step on it equals that closed loop's values of the FMU"
    if model.role == "controller" and f"{model.name}.fmu" != controller_fmu:
        same += f" to 1e-9 (the loop ran {controller_fmu}, the same controller)"
    if model.role == "controller":
        same += ("; at t = 0 it holds the first row's measured position as its command, where the loop's "
                 "controller, initialized before the plant, held the plant's outputs from before its initialization")
    lines = [f"# {model.name} (FMI {model.fmi_version}, co-simulation, {model.platform})", "",
             f"The {model.role} of tendon-mpc-cosim {tool_version()}: model predictive control of the Micro-IGES "
             f"tendon-driven surgical tool. {model.note}", "", "## The reference", "",
             f"- `{model.name}_in.csv`: its inputs, logged by the project's master in a closed loop of Table II "
             f"test 2's wiring ({controller_fmu} and MicroIgesPlant.fmu, Gauss–Seidel, controller first, "
             f"{stop_time_s:g} s): {source}.",
             f"- `{model.name}_ref.csv`: the FMU alone at its default parameters on those inputs, simulated by "
             f"{importer}, with a fixed communication step of {STEP_S} s; each input takes its row's value at "
             f"each communication point. {same}.",
             "- Left out of the reference: String outputs"
             + (f" and the wall-clock outputs {', '.join(TIMED_OUTPUTS)} (ms)." if model.role == "controller" else "."),
             f"- The FMU accepts only a communication step of {STEP_S} s (canHandleVariableCommunicationStepSize="
             f"\"false\"); other step sizes are discarded."]
    folders = _binary_folders(interface.path)
    if folders != [model.platform]:
        lines.append(f"- The FMU carries binaries for {', '.join(folders)}; this reference was computed on "
                     f"{model.platform} (x86-64 Linux) only.")
    if fmi3:
        lines.append("- FMI 3.0: an array is one column, its values space-separated, as fmusim reads and writes "
                     "them (`fmusim --interface-type cs --input-file "
                     f"{model.name}_in.csv --output-interval {STEP_S} --stop-time {stop_time_s:g} {model.name}.fmu`).")
    return "\n".join(lines + ["", "Written by `python -m cosim cross-check`.", ""])


def _binary_folders(fmu: Path) -> list[str]:
    """The ``binaries/<folder>/`` names the FMU holds, sorted."""
    import zipfile

    with zipfile.ZipFile(fmu) as zf:
        return sorted({n.split("/")[1] for n in zf.namelist() if n.startswith("binaries/") and n.count("/") >= 2})


_LICENSE = """tendon-mpc-cosim is distributed under the BSD 3-Clause License (pyproject.toml).
The FMU's documentation/licenses/ folder holds the licences of the third-party code it contains
(the FMI headers' BSD 2-Clause notice, DAQP's MIT licence, where present).
"""


def _write_model(out_dir: Path, model: Model, fmu: Path, inputs: np.ndarray, ref: np.ndarray, readme: str,
                 stop_time_s: float) -> Path:
    """One model's folder of the layout, with its files; ConfigError for a file the format finds too large."""
    folder = out_dir / "fmus" / model.fmi_version / "cs" / model.platform / TOOL / tool_version() / model.name
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copy(fmu, folder / fmu.name)
    write_csv(folder / f"{model.name}_in.csv", inputs)
    write_csv(folder / f"{model.name}_ref.csv", ref)
    (folder / f"{model.name}_ref.opt").write_text(
        f"StepSize,{STEP_S}\nStartTime,0.0\nStopTime,{stop_time_s!r}\nRelTol,0.0001\n")
    (folder / "ReadMe.md").write_text(readme)
    (folder / "LICENSE.txt").write_text(_LICENSE)
    too_big = [p.name for p in folder.iterdir() if p.suffix != ".fmu" and p.stat().st_size > MAX_FILE_BYTES]
    if too_big:
        raise ConfigError(f"cross-check: {too_big} exceed {MAX_FILE_BYTES / 1e6:g} MB: shorten --stop-time")
    return folder


def write_cross_check(out_dir: Path, *, fmu_dir: Path = DEFAULT_FMU_DIR, stop_time_s: float = 0.2,
                      models: Sequence[Model] = MODELS) -> CrossCheckResult:
    """Write the compatibility files of every model of ``models`` whose FMU is in ``fmu_dir``
    (see the module docstring). A missing FMU is left out with its reason.

    Raises:
        ConfigError: ``stop_time_s`` not a positive multiple of the step, no controller FMU, an FMU
            larger than the format allows.
    """
    from cosim.core.interface import read_interface
    from cosim.core.isolation import run_in_subprocess

    steps = round(stop_time_s / STEP_S)
    if not (steps >= 2 and abs(steps * STEP_S - stop_time_s) < 1e-9):
        raise ConfigError(f"--stop-time: expected a multiple of {STEP_S} s of at least 2 steps, got {stop_time_s!r}")
    fmu_dir, out_dir = Path(fmu_dir), Path(out_dir)
    result = CrossCheckResult(left_out=dict(NOT_CROSS_CHECKED))
    controller_fmu = next((f"{n}.fmu" for n in ("TendonMpcNative", "TendonMpc") if (fmu_dir / f"{n}.fmu").is_file()),
                          None)
    if controller_fmu is None or not (fmu_dir / "MicroIgesPlant.fmu").is_file():
        raise ConfigError(f"cross-check: {fmu_dir} lacks a controller FMU or MicroIgesPlant.fmu "
                          f"(run 'python -m cosim build')")
    loops = result.loops
    with tempfile.TemporaryDirectory(prefix="cosim_cross_check_") as tmp:
        for model in models:
            fmu = fmu_dir / f"{model.name}.fmu"
            if not fmu.is_file():
                result.left_out[model.name] = f"{fmu} is not built"
                log.warning("cross-check: %s left out: %s", model.name, result.left_out[model.name])
                continue
            if fmu.stat().st_size > MAX_FMU_BYTES:
                raise ConfigError(f"cross-check: {fmu.name} is {fmu.stat().st_size / 1e6:.1f} MB, the format allows "
                                  f"{MAX_FMU_BYTES / 1e6:g} MB")
            if model.role not in loops:
                loops[model.role] = run_in_subprocess(closed_loop, fmu_dir, controller_fmu, model.role, stop_time_s,
                                                      Path(tmp) / model.role)
            interface = read_interface(fmu)
            source, shift = ("plant", 0) if model.role == "controller" else ("controller", 1)
            inputs = input_table(interface, loops[model.role], source, shift)
            outputs = [name for name, s in _grouped(interface, "output")
                       if s[0].type != "String" and s[0].name not in TIMED_OUTPUTS]
            ref = run_in_subprocess(simulate, fmu, inputs, outputs, steps * STEP_S)
            folder = _write_model(out_dir, model, fmu, inputs, ref,
                                  _readme(model, interface, stop_time_s, controller_fmu), steps * STEP_S)
            result.folders[model.name] = folder
    return result
