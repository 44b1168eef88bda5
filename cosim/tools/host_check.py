"""``python -m cosim check --host c``: every FMU through our C host, compared with the fmpy master.

Each case is a system run twice, by :func:`cosim.core.master.run_system` (fmpy, in a child process)
and by the C host (:mod:`cosim.tools.c_host`, its own process), from the same :class:`SystemConfig`.
A case passes when the host exits 0 (every FMI call returned fmi2OK, and nothing crashed at
unload or exit) and every column the two logged agrees to :data:`TOLERANCE` (Integer, Boolean and
String columns exactly). The cases (:func:`cases`):

- ``plant``: MicroIgesPlant alone, 2 s on the scripted command of ``systems/plant_demo.toml``;
- ``controller``: TendonMpc alone, 1 s on a held measured state (the start posture of test 2);
- ``loop-gauss-seidel``, ``loop-jacobi``, ``loop-jacobi-exchanged``: TendonMpc + MicroIgesPlant,
  test 2 for 5 s, stepped Gauss–Seidel, Jacobi, and Jacobi with the outputs of initialization
  handed over before the first step (what OMSimulator does);
- ``controller-native``: TendonMpcNative alone, as ``controller``, the host run with no
  ``LD_PRELOAD`` and no ``PYTHONPATH`` (the native FMU needs no Python); ``loop-native``: it with
  MicroIgesPlant, test 2 for 5 s, Gauss–Seidel;
- ``hil``: HilAdapter alone against ``cosim emulate`` for 1 s, no command, the robot at rest in
  its own start posture: its state then does not depend on the wall-clock timing, so both runs
  must agree exactly on it (positions, velocities, state_valid). The robot ticks on its own clock,
  so a moving robot is sampled at other instants by each run: agreement to 1e-9 is possible only
  at rest; the closed loop through the emulator is tested against its own bounds elsewhere
  (tests/cosim/hil). Torques (per-tick sensor noise) and link counters are not compared.

Schedules (no FMU) become the host's inputs CSV: row 0 holds their values at t = 0, row k+1 at
t_{k+1}, which is what the master hands a component that steps after the schedule.
"""

from __future__ import annotations

import contextlib
import functools
import os
import csv
import logging
import math
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Sequence

from cosim.tools.c_host import HostFmu, HostPlan, HostRun, build_host, extract_fmu, run_host
from cosim.core.errors import CosimError, HostError
from cosim.core.schedule import Schedule
from cosim.core.system_records import FmuComponent, ScheduleComponent, SystemConfig

log = logging.getLogger(__name__)

#: Largest difference accepted between a Real column of the host and of the master.
TOLERANCE = 1e-9


@dataclass(frozen=True, kw_only=True)
class CaseResult:
    """One case: the host's first nonzero exit code (0 if none), the largest Real difference, the
    mismatches found, and how many host runs there were and how many exited 0."""

    name: str
    returncode: int
    max_diff: float
    rows: int
    problems: tuple[str, ...]
    runs: int = 1
    clean_exits: int = 0

    @property
    def passed(self) -> bool:
        return self.returncode == 0 and not self.problems


def plan_from_system(system: SystemConfig, work_dir: Path, *, final_step_s: float = 0.0,
                     exchange_after_init: bool | None = None) -> HostPlan:
    """The host plan running ``system`` as the master would (components in step order).

    Every FMU output is logged (as ``component.variable``), every FMU parameter of the system is
    a start value. Schedules must step before the components they feed (Gauss–Seidel).

    Raises:
        HostError: a schedule feeds a component under Jacobi coupling or steps after it.
    """
    work_dir = Path(work_dir)
    exp = system.experiment
    fmus: list[HostFmu] = []
    schedules: dict[str, ScheduleComponent] = {}
    starts: list[tuple[str, str, object]] = []
    outputs: list[tuple[str, str]] = []
    order = [c.name for c in system.components]
    for comp in system.components:
        if isinstance(comp, FmuComponent):
            fmu = extract_fmu(comp.fmu, comp.name, work_dir / "fmus")
            fmus.append(fmu)
            starts += [(comp.name, name, value) for name, value in comp.parameters.items()]
            outputs += [(comp.name, v.name) for v in comp.interface.variables.values() if v.causality == "output"]
        else:
            schedules[comp.name] = comp
    connections, inputs = [], []
    for con in system.connections:
        src, dst = con.source, con.target
        if src.component in schedules:
            if exp.coupling != "gauss-seidel" or order.index(src.component) > order.index(dst.component):
                raise HostError(f"schedule {src.component!r} feeds {dst.component!r}: the host takes schedules "
                                f"only stepped before their targets under Gauss-Seidel coupling")
            inputs.append((dst.component, dst.variable, f"{src.component}.{src.variable}"))
        else:
            connections.append((src.component, src.variable, dst.component, dst.variable))
    inputs_csv = None
    if schedules:
        inputs_csv = work_dir / "inputs.csv"
        _write_schedule_rows(inputs_csv, list(schedules.values()), exp.n_steps, exp.step_s)
    coupling = "jacobi" if exp.coupling.startswith("jacobi") else "gauss-seidel"
    exchanged = exp.exchange_after_init if exchange_after_init is None else exchange_after_init
    return HostPlan(fmus=fmus, steps=exp.n_steps, step_s=exp.step_s, stop_time_s=exp.stop_time_s,
                    coupling=coupling, exchange_after_init=exchanged, starts=starts, connections=connections,
                    inputs=inputs, inputs_csv=inputs_csv, outputs=outputs, final_step_s=final_step_s,
                    realtime=system.realtime)


def _write_schedule_rows(path: Path, schedules: Sequence[ScheduleComponent], n_steps: int, step_s: float) -> None:
    evaluators = [(s.name, Schedule(s.table)) for s in schedules]
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow([f"{name}.{sig}" for name, ev in evaluators for sig in ev.signals])
        for k in range(n_steps + 1):
            w.writerow([repr(v) for _, ev in evaluators for v in ev.at(k * step_s)])


def _read_columns(path: Path, *, strip_units: bool) -> dict[str, list[str]]:
    with Path(path).open(newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return {}
    names = [h.split(" [")[0] if strip_units else h for h in rows[0]]
    return {name: [r[i] for r in rows[1:] if len(r) == len(names)] for i, name in enumerate(names)}


def compare_runs(master_csv: Path, host_csv: Path, *, tolerance: float = TOLERANCE,
                 noisy: Sequence[str] = (), only: Sequence[str] = ()) -> tuple[float, int, list[str]]:
    """(largest Real difference, rows compared, problems) between the master's trajectory.csv and
    the host's outputs CSV, over the columns the host logged (``only``: just these). ``noisy``:
    columns only checked for being finite numbers on both sides."""
    ours, theirs = _read_columns(master_csv, strip_units=True), _read_columns(host_csv, strip_units=False)
    problems: list[str] = []
    n_ours, n_theirs = len(ours.get("time", [])), len(theirs.get("time", []))
    if n_ours != n_theirs:
        problems.append(f"rows: the master logged {n_ours}, the host {n_theirs}")
    rows = min(n_ours, n_theirs)
    worst = 0.0
    missing = [c for c in only if c not in theirs]
    if missing:
        problems.append(f"columns {missing}: not in the host's log")
    for name, col in theirs.items():
        if name == "time" or (only and name not in only):
            continue
        if name not in ours:
            problems.append(f"column {name}: not in the master's log")
            continue
        for k in range(rows):
            a, b = ours[name][k], col[k]
            fa, fb = _number(a), _number(b)
            if fa is None or fb is None:
                if a.strip('"') != b.strip('"'):
                    problems.append(f"{name} row {k}: master {a!r}, host {b!r}")
                    break
                continue
            if name in noisy:
                if not (math.isfinite(fa) and math.isfinite(fb)):
                    problems.append(f"{name} row {k}: not finite (master {a}, host {b})")
                    break
                continue
            d = abs(fa - fb)
            worst = max(worst, d) if not math.isnan(d) else math.inf
            if not d <= tolerance:
                problems.append(f"{name} row {k}: master {fa!r}, host {fb!r} (difference {d:.3g} > {tolerance:g})")
                break
    return worst, rows, problems


def _number(text: str) -> float | None:
    if text in ("True", "False"):
        return float(text == "True")
    try:
        return float(text)
    except ValueError:
        return None


def run_case(name: str, system: SystemConfig, work_dir: Path, *, exe: Path | None = None,
             noisy: Sequence[str] = (), only: Sequence[str] = (), repeat: int = 1,
             without_python: bool = False) -> CaseResult:
    """Run ``system`` through the master (child process) and ``repeat`` times through the host;
    compare each host run with the master's (see the module docstring). ``without_python``: the
    host runs with no LD_PRELOAD and no PYTHONPATH (FMUs that need no Python, the native controller)."""
    if repeat < 1:
        raise ValueError(f"repeat: expected at least 1 run, got {repeat!r}")
    from cosim.core.isolation import run_in_subprocess
    from cosim.core.master import run_system

    work_dir = Path(work_dir)
    master_dir = work_dir / "master"
    run_in_subprocess(run_system, system, master_dir, realtime_priority=False)
    plan = plan_from_system(system, work_dir / "host")
    problems: list[str] = []
    codes: list[int] = []
    worst, rows = 0.0, 0
    for attempt in range(repeat):
        env = ({k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", "PYTHONPATH")}
               if without_python else None)
        run: HostRun = run_host(plan, work_dir / "host", exe=exe, env=env)
        codes.append(run.returncode)
        if run.returncode != 0:
            tail = " | ".join(run.log.strip().splitlines()[-4:])
            problems.append(f"run {attempt + 1}: host exit code {run.returncode} "
                            f"({'killed by a signal' if run.crashed else 'FMI status'}): {tail}")
        w, rows, diffs = compare_runs(master_dir / "trajectory.csv", run.outputs_csv, noisy=noisy, only=only)
        worst = max(worst, w)
        problems += [f"run {attempt + 1}: {d}" for d in diffs] if repeat > 1 else diffs
    first_bad = next((c for c in codes if c != 0), 0)
    return CaseResult(name=name, returncode=first_bad, max_diff=worst, rows=rows, problems=tuple(problems),
                      runs=len(codes), clean_exits=codes.count(0))


# --- the cases of ``cosim check --host c`` ---------------------------------------------------------

#: Columns that measure wall-clock time (solver timings): compared only for being finite.
TIMING_COLUMNS = ("controller.solve_time", "controller.qp_time")
#: The HIL case compares the robot's state only: its torques carry per-tick sensor noise and the
#: link's counters and round-trip times depend on the wall clock.
HIL_STATE_COLUMNS = tuple(f"plant.{q}_{m}" for q in ("theta", "theta_dot")
                          for m in ("R", "e1", "e2", "W", "j1")) + ("plant.state_valid",)


@dataclass(frozen=True, kw_only=True)
class Case:
    """A named system and what its comparison leaves out (see :func:`compare_runs`)."""

    name: str
    system: Callable[[Path], SystemConfig]  # fmu_dir -> the system
    noisy: tuple[str, ...] = TIMING_COLUMNS
    only: tuple[str, ...] = ()  # compare just these columns (all when empty)
    needs_robot: bool = False
    without_python: bool = False  # the host's environment has no LD_PRELOAD, no PYTHONPATH


def _plant_alone(fmu_dir: Path) -> SystemConfig:
    from cosim.core.system import load_system

    return load_system(_SYSTEMS / "plant_demo.toml", stop_time_s=2.0, fmu_dir=fmu_dir)


def _controller_alone(fmu_dir: Path, controller: str = "python") -> SystemConfig:
    """The controller FMU (``controller``: a key of CONTROLLER_FMUS) on a held measured state: test
    2's start posture at rest, no torque, no echo.

    The supervisor is off: it watches a robot follow the plan, and this state never moves."""
    import tomllib

    from cosim.core.system import system_from_dict
    from cosim.paper.scenarios import CONTROLLER_FMUS, start_posture_rad
    from plant_models.params import MOTOR_NAMES, TORQUE_NAMES

    doc = tomllib.loads((_SYSTEMS / "test2.toml").read_text())
    held = {f"theta_{m}": [v, v] for m, v in zip(MOTOR_NAMES, start_posture_rad())}
    held.update({f"theta_dot_{m}": [0.0, 0.0] for m in MOTOR_NAMES})
    held.update({f"tau_{name}": [0.0, 0.0] for name in TORQUE_NAMES})
    component = dict(doc["components"]["controller"])
    component["parameters"] = dict(component["parameters"], supervisor=0)
    component["fmu"] = CONTROLLER_FMUS[controller]
    doc = {"experiment": {"stop_time_s": 1.0, "order": ["measured", "controller"]},
           "components": {"measured": {"time_s": [0.0, 1.0], "values": held, "interpolation": "hold"},
                          "controller": component},
           "connections": [["measured.*", "controller.*"]]}
    return system_from_dict(doc, path=_SYSTEMS / "controller_alone.toml", fmu_dir=fmu_dir)


def _loop(coupling: str, exchange_after_init: bool = False,
          controller: str = "python") -> Callable[[Path], SystemConfig]:
    def make(fmu_dir: Path) -> SystemConfig:
        import dataclasses

        from cosim.core.system import load_system
        from cosim.paper.scenarios import CONTROLLER_FMUS

        system = load_system(_SYSTEMS / "test2.toml", stop_time_s=5.0, fmu_dir=fmu_dir, coupling=coupling,
                             fmus={"controller": CONTROLLER_FMUS[controller]})
        if exchange_after_init:
            system = dataclasses.replace(system, experiment=dataclasses.replace(
                system.experiment, exchange_after_init=True))
        return system
    return make


def _hil_alone(port: int) -> Callable[[Path], SystemConfig]:
    def make(fmu_dir: Path) -> SystemConfig:
        import tomllib

        from cosim.core.system import system_from_dict

        doc = tomllib.loads((_SYSTEMS / "test2_hil.toml").read_text())
        # The start posture left at the robot's own (0): a robot told another one moves there on
        # its own clock, and what the runs sample of that motion depends on the wall clock.
        plant = {"fmu": doc["components"]["plant"]["fmu"], "realtime": True, "parameters": {"port": port}}
        doc = {"experiment": {"stop_time_s": 1.0, "overrun": "skip"}, "components": {"plant": plant}}
        return system_from_dict(doc, path=_SYSTEMS / "hil_alone.toml", fmu_dir=fmu_dir)
    return make


def _systems_dir() -> Path:
    from cosim.core.paths import REPO_ROOT

    return REPO_ROOT / "systems"


_SYSTEMS = _systems_dir()


def cases(robot_port: int | None = None) -> list[Case]:
    """The cases in the order they run; the HIL case only with a robot's port."""
    found = [Case(name="plant", system=_plant_alone),
             Case(name="controller", system=_controller_alone),
             Case(name="loop-gauss-seidel", system=_loop("gauss-seidel")),
             Case(name="loop-jacobi", system=_loop("jacobi")),
             Case(name="loop-jacobi-exchanged", system=_loop("jacobi", exchange_after_init=True)),
             # The native controller: alone with no Python in the host's environment, and in the loop.
             Case(name="controller-native", system=functools.partial(_controller_alone, controller="native"),
                  without_python=True),
             Case(name="loop-native", system=_loop("gauss-seidel", controller="native"))]
    if robot_port is not None:
        found.append(Case(name="hil", system=_hil_alone(robot_port), noisy=(), only=HIL_STATE_COLUMNS,
                          needs_robot=True))
    return found


@contextlib.contextmanager
def emulated_robot(fmu_dir: Path, timeout_s: float = 60.0) -> Iterator[int]:
    """``python -m cosim emulate --port 0`` on the plant FMU of ``fmu_dir``; yields its port."""
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "cosim", "emulate", "--port", "0", "--protocol", "2",
                             "--fmu", str(Path(fmu_dir) / "MicroIgesPlant.fmu")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline() if proc.stdout else ""
        prefix = "emulator listening on 127.0.0.1:"
        if not line.startswith(prefix):
            raise HostError(f"the robot emulator did not start: {line}{proc.stderr.read() if proc.stderr else ''}")
        yield int(line.rsplit(":", 1)[1])
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def check_c_host(fmu_dir: Path, work_dir: Path | None = None, *, with_hil: bool = True,
                 names: Sequence[str] = (), repeat: int = 1,
                 progress: Callable[[CaseResult], None] | None = None) -> list[CaseResult]:
    """Run every case (or those in ``names``) and return their results (see the module docstring).
    ``repeat``: host runs per case (each must exit 0: a crash at unload shows as a signal).

    Raises:
        HostError: the host cannot be built, or the robot emulator does not start.
    """
    exe = build_host()
    with contextlib.ExitStack() as stack:
        root = Path(work_dir) if work_dir is not None else Path(stack.enter_context(
            tempfile.TemporaryDirectory(prefix="cosim_c_host_")))
        unknown = sorted(set(names) - {c.name for c in cases(0)})
        if unknown:
            raise HostError(f"case: expected names from {[c.name for c in cases(0)]}, got {unknown}")
        port = (stack.enter_context(emulated_robot(fmu_dir))
                if with_hil and (not names or "hil" in names) else None)
        results = []
        for case in cases(port):
            if names and case.name not in names:
                continue
            try:
                result = run_case(case.name, case.system(Path(fmu_dir)), root / case.name, exe=exe,
                                  noisy=case.noisy, only=case.only, repeat=repeat,
                                  without_python=case.without_python)
            except CosimError as exc:  # the master's run failed: the case fails, the others still run
                result = CaseResult(name=case.name, returncode=-1, max_diff=math.inf, rows=0,
                                    problems=(f"{type(exc).__name__}: {exc}",))
            results.append(result)
            if progress is not None:
                progress(result)
        return results
