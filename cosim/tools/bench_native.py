"""The native controller (TendonMpcNative.fmu) in ``python -m cosim bench``.

Four numbers, all on Table II test 2 (``systems/test2.toml``):

- **The 30 s closed loop** with the native controller and the plant FMU through the master
  (:func:`cosim.tools.bench_system.fmu_closed_loop` with the controller slot swapped), and its
  per-step split: the controller's own step (its ``solve_time`` output, timed inside the C
  around the step), the plant's physics, and the rest (FMI calls, the master, the CSV row).
- **The step inside our C host** (:mod:`cosim.tools.c_host`): the native FMU alone, driven by the
  inputs the controller saw in that closed loop (a replay: the same inputs give the same
  commands, which is checked), its ``solve_time`` output per step. No Python in that process.
- **doStep through fmpy**: the same replay in this process, each ``fmi2DoStep`` call timed from
  Python (fmpy's ctypes call included, setting the inputs not), of TendonMpcNative.fmu and of
  TendonMpc.fmu (the pythonfmu wrapper over the same core: its commands must be the loop's too).
- **The Python API's step** (``fmu_controller.core_controller.CoreController``, the core library
  TendonMpc.fmu ships): each ``step()`` call timed in an in-process loop with the plant's Python
  core, the bench's configuration (``bench_system.BENCH_PARAMETERS``), inputs written and outputs copied.

The replay makes the doStep timings independent of the plant: they measure the controller on the
inputs of a real closed loop, step for step.
"""

from __future__ import annotations

import csv as csv_module
import os
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from cosim.paper.scenarios import CONTROLLER_FMUS
from cosim.tools.bench_system import BENCH_PARAMETERS, CLOSED_LOOP_S, CLOSED_LOOP_TEST, fmu_closed_loop

NATIVE_FMU = CONTROLLER_FMUS["native"]
#: Aims (issue "native controller FMU"): the step inside the C host, median and p99 (µs); doStep
#: through fmpy, median (µs); the controller's share of the 30 s closed loop's wall time (%).
AIM_STEP_MEDIAN_US, AIM_STEP_P99_US, AIM_DO_STEP_MEDIAN_US, AIM_SHARE_PERCENT = 50.0, 150.0, 100.0, 15.0
#: Aim (issue "One controller, written once"): TendonMpc.fmu's doStep through fmpy, median (µs).
AIM_PYTHON_FMU_DO_STEP_MEDIAN_US = 120.0
#: Aim (the same issue): the Python API's step on the core, median (µs).
AIM_CORE_API_STEP_MEDIAN_US = 60.0
#: Steps of the Python API's loop.
CORE_API_STEPS = 300
PYTHON_FMU = CONTROLLER_FMUS["python"]
#: The C host replay's commands must equal the closed loop's to this (rad): the same inputs into
#: the same code. Anything above is a bug worth stopping the benchmark for.
REPLAY_TOL_RAD = 1e-12


def bench_native(fmu_dir: Path, *, stop_time_s: float = CLOSED_LOOP_S, warmup_steps: int = 10,
                 stats_of: Callable[[np.ndarray], dict[str, float]],
                 echo: Callable[[str], None] = print) -> dict[str, Any]:
    """The native controller's numbers (module docstring) with the FMUs in ``fmu_dir``.

    Returns {"closed_loop": fmu_closed_loop's dict + "controller_share", "c_host_step_us": stats,
    "fmpy_do_step_us": stats, "python_fmu_do_step_us": stats (TendonMpc.fmu), "core_api_step_us":
    stats (the Python API), "replay_max_diff_rad"}; ``stats_of`` turns step times (s) into the
    bench's statistics. The first ``warmup_steps`` of each are left out.
    """
    echo(f"native controller: closed loop of test {CLOSED_LOOP_TEST}, {stop_time_s:g} s, with {NATIVE_FMU} ...")
    with tempfile.TemporaryDirectory(prefix="cosim_bench_native_") as tmp:
        csv = Path(tmp) / "trajectory.csv"
        loop = fmu_closed_loop(fmu_dir, stop_time_s, controller_fmu=NATIVE_FMU, keep_csv=csv)
        loop["controller_share"] = loop["controller_solve_s"] / loop["wall_s"]
        replay = _Replay(Path(fmu_dir), csv)
        echo("native controller: the same inputs replayed in the C host and through fmpy ...")
        host_s, host_diff = replay.c_host(Path(tmp) / "host")
        fmpy_s, fmpy_diff = replay.fmpy_do_steps()
        echo(f"native controller: the same inputs replayed through {PYTHON_FMU} (the same core) ...")
        python_s, python_diff = replay.fmpy_do_steps(Path(fmu_dir) / PYTHON_FMU)
        echo(f"controller core: its Python API in a loop with the plant, {CORE_API_STEPS} steps ...")
        api_s = core_api_loop(Path(fmu_dir) / PYTHON_FMU, Path(tmp) / "core", CORE_API_STEPS)
    return {"closed_loop": loop, "c_host_step_us": stats_of(host_s[warmup_steps:]),
            "fmpy_do_step_us": stats_of(fmpy_s[warmup_steps:]), "python_fmu_do_step_us": stats_of(python_s[warmup_steps:]),
            "core_api_step_us": stats_of(api_s[warmup_steps:]),
            "replay_max_diff_rad": max(host_diff, fmpy_diff, python_diff)}


class _Replay:
    """The controller's inputs of a closed-loop trajectory, fed to the native FMU alone."""

    def __init__(self, fmu_dir: Path, csv: Path) -> None:
        from cosim.core.system import load_system
        from cosim.paper.scenarios import system_path
        from cosim.paper.trajectory import read_trajectory
        from fmu_controller.controller_spec import CONTROLLER_INPUTS, INTEGER_INPUTS, STATE_VALID_INPUT
        from plant_models.params import MOTOR_NAMES

        system = load_system(system_path(CLOSED_LOOP_TEST), fmu_dir=fmu_dir, fmus={"controller": NATIVE_FMU})
        ctl = system.component("controller")
        self.fmu, self.parameters = ctl.fmu, dict(ctl.parameters)
        traj = read_trajectory(csv)
        self.inputs = [s.name for s in (*CONTROLLER_INPUTS, STATE_VALID_INPUT, *INTEGER_INPUTS)]
        # Gauss-Seidel, controller first: step k reads the plant's outputs of row k (row 0 before
        # initialization ends), the master's order (cosim.core.master).
        self.rows = np.column_stack([np.asarray(traj.columns[f"plant.{name}"], float) for name in self.inputs])
        self.commands = np.column_stack([np.asarray(traj.columns[f"controller.theta_cmd_{m}"], float)
                                         for m in MOTOR_NAMES])
        self.steps = len(self.rows) - 1
        self.motors = MOTOR_NAMES

    def _check(self, commands: np.ndarray) -> float:
        diff = float(np.max(np.abs(commands - self.commands[1:len(commands) + 1])))
        if not diff <= REPLAY_TOL_RAD:
            raise RuntimeError(f"native replay: commands differ from the closed loop's by {diff:.3g} rad "
                               f"(> {REPLAY_TOL_RAD:g}): the same inputs must give the same commands")
        return diff

    def c_host(self, work: Path) -> tuple[np.ndarray, float]:
        """Step times (s, from the FMU's solve_time) and the largest command difference, in our C host."""
        from cosim.tools.c_host import HostPlan, extract_fmu, run_host

        work.mkdir(parents=True, exist_ok=True)
        csv = work / "inputs.csv"
        table = np.vstack([self.rows[:1], self.rows])  # host row 0: before exitInitializationMode
        np.savetxt(csv, table, delimiter=",", header=",".join(self.inputs), comments="", fmt="%.17g")
        host_fmu = extract_fmu(self.fmu, "controller", work / "fmus")
        outputs = [("controller", "solve_time")] + [("controller", f"theta_cmd_{m}") for m in self.motors]
        plan = HostPlan(fmus=[host_fmu], steps=self.steps, starts=[("controller", k, v)
                                                                   for k, v in self.parameters.items()],
                        inputs=[("controller", name, name) for name in self.inputs], inputs_csv=csv, outputs=outputs)
        # No LD_PRELOAD, no PYTHONPATH: the native FMU needs no Python.
        env = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", "PYTHONPATH")}
        run = run_host(plan, work / "run", env=env)
        if run.returncode != 0:
            raise RuntimeError(f"C host run of {NATIVE_FMU} exited {run.returncode}: {run.log[-500:]}")
        with open(run.outputs_csv, newline="") as f:
            rows = list(csv_module.DictReader(f))[1:]  # row 0: after initialization, no step yet
        commands = np.array([[float(r[f"controller.theta_cmd_{m}"]) for m in self.motors] for r in rows])
        return np.array([float(r["controller.solve_time"]) for r in rows]) / 1e3, self._check(commands)

    def fmpy_do_steps(self, fmu: Path | None = None) -> tuple[np.ndarray, float]:
        """Wall time of each fmi2DoStep call through fmpy (s), and the largest command difference,
        of ``fmu`` (default the native FMU; it must have the same variables)."""
        from fmpy import extract, read_model_description
        from fmpy.fmi2 import FMU2Slave

        fmu = self.fmu if fmu is None else fmu
        md = read_model_description(str(fmu))
        refs = {v.name: (v.type, v.valueReference) for v in md.modelVariables}
        unzipped = extract(str(fmu))
        slave = FMU2Slave(guid=md.guid, unzipDirectory=unzipped, modelIdentifier=md.coSimulation.modelIdentifier,
                          instanceName="controller")
        setters = {"Real": slave.setReal, "Integer": slave.setInteger, "Boolean": slave.setBoolean,
                   "String": slave.setString}
        cmd_refs = [refs[f"theta_cmd_{m}"][1] for m in self.motors]
        kinds = [refs[name] for name in self.inputs]
        times, commands = np.empty(self.steps), np.empty((self.steps, len(self.motors)))
        slave.instantiate()
        try:
            slave.setupExperiment(startTime=0.0)
            for name, value in self.parameters.items():
                typ, vr = refs[name]
                setters[typ]([vr], [value.encode() if typ == "String" else value])
            slave.enterInitializationMode()
            self._set(setters, kinds, self.rows[0])
            slave.exitInitializationMode()
            for k in range(self.steps):
                self._set(setters, kinds, self.rows[k])
                t0 = time.perf_counter()
                slave.doStep(currentCommunicationPoint=k * 0.01, communicationStepSize=0.01)
                times[k] = time.perf_counter() - t0
                commands[k] = slave.getReal(cmd_refs)
            slave.terminate()
        finally:
            slave.freeInstance()
        return times, self._check(commands)

    @staticmethod
    def _set(setters: dict, kinds: list[tuple[str, int]], row: np.ndarray) -> None:
        for (typ, vr), value in zip(kinds, row):
            setters[typ]([vr], [float(value) if typ == "Real" else (int(value) if typ == "Integer" else bool(value))])


def core_api_loop(fmu: Path, work: Path, steps: int) -> np.ndarray:
    """Wall time (s) of each ``CoreController.step`` call, the core library of the Python FMU ``fmu``,
    in a closed loop with the plant's Python core (lock-step: each state answers the last command)."""
    from cosim.packaging.core_library import library_of_fmu
    from fmu_controller.controller_spec import config_from_parameters, default_parameters
    from fmu_controller.core_controller import CoreController
    from plant_models import kinematics as K
    from plant_models.transmission import TendonPlant

    path = config_from_parameters({**default_parameters(), **BENCH_PARAMETERS}).path
    plant = TendonPlant(theta0=K.inverse_kinematics(path.point(0.0)))
    ctl = CoreController(BENCH_PARAMETERS, library=library_of_fmu(fmu, work), theta0=plant.theta)
    theta, theta_dot, echo = plant.theta.copy(), plant.theta_dot.copy(), -1
    times = np.empty(steps)
    for k in range(steps):
        t0 = time.perf_counter()
        r = ctl.step(theta, theta_dot, applied_step=echo)
        times[k] = time.perf_counter() - t0
        out = plant.step(r.theta_rad, r.theta_dot_rad_s)
        theta, theta_dot, echo = out.theta, out.theta_dot, r.cmd_step
    return times


def format_native(native: dict[str, Any]) -> list[str]:
    """The bench table's lines for :func:`bench_native`'s result."""
    loop = native["closed_loop"]
    per = 1e6 / loop["steps"]
    lines = []
    for label, key in (("native (step, C host)", "c_host_step_us"), ("native (doStep, fmpy)", "fmpy_do_step_us"),
                       ("TendonMpc (doStep, fmpy)", "python_fmu_do_step_us"),
                       ("core (Python API)", "core_api_step_us")):
        s = native[key]
        lines.append(f"{label:24s} {s['median']:9.0f} {s['p90']:9.0f} {s['p99']:9.0f} {s['max']:9.0f}")
    lines.append(f"closed loop with {NATIVE_FMU}, test {CLOSED_LOOP_TEST}, {loop['simulated_s']:g} s simulated: "
                 f"{loop['wall_s']:.2f} s wall stepping, controller share {100 * loop['controller_share']:.1f} %")
    lines.append(f"  per step: controller step {loop['controller_solve_s'] * per:.0f} µs, plant physics "
                 f"{loop['plant_core_s'] * per:.0f} µs, FMU layer and master {loop['fmu_overhead_us_per_step']:.0f} µs")
    lines.append(f"  replayed in the C host and through fmpy (both FMUs): commands equal the loop's to "
                 f"{native['replay_max_diff_rad']:.1g} rad")
    return lines


def native_aims(result: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The native aims of a bench result with their measured values (None: not measured)."""
    steps = result["mpc_step_us"]
    loop = result.get("native_closed_loop")
    values = {"native_median_us": (AIM_STEP_MEDIAN_US, steps.get("native", {}).get("median")),
              "native_p99_us": (AIM_STEP_P99_US, steps.get("native", {}).get("p99")),
              "native_do_step_median_us": (AIM_DO_STEP_MEDIAN_US, steps.get("native_do_step_fmpy", {}).get("median")),
              "python_fmu_do_step_median_us": (AIM_PYTHON_FMU_DO_STEP_MEDIAN_US,
                                               steps.get("python_fmu_do_step_fmpy", {}).get("median")),
              "core_api_step_median_us": (AIM_CORE_API_STEP_MEDIAN_US, steps.get("core_api", {}).get("median")),
              "native_controller_share_percent": (AIM_SHARE_PERCENT,
                                                  None if loop is None else 100.0 * loop["controller_share"])}
    return {key: {"aim": aim, "value": value, "met": None if value is None else value <= aim}
            for key, (aim, value) in values.items()}
