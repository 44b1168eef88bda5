"""``python -m cosim platform-check``: TendonMpcNative.fmu's binaries give the linux64 answers on every platform.

The reference is test 2 (``systems/test2.toml``) for 30 s: TendonMpcNative.fmu and the plant FMU in
our C host on linux64, Gauss–Seidel, controller first (the system's order). The plant FMU needs
Python, which only linux64 has here, so each platform runs the controller alone, in its own build
of the C host (win64 under wine, aarch64 under qemu-aarch64), on the measured state the plant gave
in the reference, row for row (the host's inputs CSV: row 0 before exitInitializationMode, the
plant's outputs after enterInitializationMode in the loop; row k+1 before step k, the plant's
row k). Its commands must be the
reference's to :data:`COMMAND_TOLERANCE_RAD`, its integer and text outputs exactly; every other
output's largest difference is reported. The same replay on linux64 must give the reference to
the bit: that checks the replay itself.

A platform whose cross compiler or runner is missing is reported as skipped with what to install
(the Debian packages of :data:`cosim.packaging.platforms.PLATFORMS`).
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

from cosim.core.errors import HostError
from cosim.packaging.platforms import PLATFORMS, platform
from cosim.tools.c_host import HostPlan, extract_fmu, run_host

#: What the issue asks of every platform against linux64: commands within 1e-9 rad.
COMMAND_TOLERANCE_RAD = 1e-9
#: Outputs timed on the wall clock: never compared.
TIMED = ("controller.solve_time", "controller.qp_time")
CONTROLLER = "controller"


@dataclass(frozen=True, kw_only=True)
class PlatformResult:
    """One platform's replay against the reference: exit code, differences, what went wrong."""

    platform: str
    returncode: int = 0
    rows: int = 0
    max_command_diff: float = math.nan  #: theta_cmd_* (rad) and theta_dot_cmd_* (rad/s)
    max_other_diff: float = math.nan  #: every other Real output but the timings
    worst_other: str = ""
    seconds: float = 0.0
    problems: tuple[str, ...] = ()
    skipped: str = ""  #: why it did not run (tools missing); empty if it ran

    @property
    def passed(self) -> bool:
        return not self.skipped and self.returncode == 0 and not self.problems


def reference_loop(fmu_dir: Path, work: Path, *, stop_time_s: float = 30.0) -> tuple[HostPlan, Path]:
    """Test 2 with TendonMpcNative.fmu and the plant in the linux64 C host; (its plan, its outputs CSV)."""
    from cosim.core.system import load_system
    from cosim.paper.scenarios import CONTROLLER_FMUS, system_path
    from cosim.tools.host_check import plan_from_system

    system = load_system(system_path(2), fmu_dir=Path(fmu_dir), stop_time_s=stop_time_s,
                         fmus={CONTROLLER: CONTROLLER_FMUS["native"]})
    plan = dataclasses.replace(plan_from_system(system, Path(work) / "loop"),
                               init_outputs_csv=Path(work) / "loop" / "init_outputs.csv")
    run = run_host(plan, Path(work) / "loop")
    if run.returncode != 0:
        raise HostError(f"the linux64 reference loop exited {run.returncode}: "
                        + " | ".join(run.log.strip().splitlines()[-4:]))
    return plan, run.outputs_csv


def _rows(path: Path) -> tuple[list[str], list[list[str]]]:
    with Path(path).open(newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], rows[1:]


def replay_plan(loop: HostPlan, loop_csv: Path, work: Path, target_platform: str, controller_fmu: Path) -> HostPlan:
    """The controller of ``loop`` (``controller_fmu``) alone, for ``target_platform``, on the loop's plant outputs."""
    fmu = extract_fmu(controller_fmu, CONTROLLER, Path(work) / "fmus", target_platform=target_platform)
    feeds = [(src, out, inp) for src, out, dst, inp in loop.connections if dst == CONTROLLER]
    header, rows = _rows(loop_csv)
    _, init = _rows(loop.init_outputs_csv)
    columns = [header.index(f"{src}.{out}") for src, out, _ in feeds]
    inputs_csv = Path(work) / "inputs.csv"
    inputs_csv.parent.mkdir(parents=True, exist_ok=True)
    with inputs_csv.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow([f"{src}.{out}" for src, out, _ in feeds])
        for row in [init[0], *rows[:-1]]:  # for initialization what it saw then, then row k before step k
            w.writerow([row[c] for c in columns])
    return dataclasses.replace(
        loop, fmus=[fmu], connections=(), starts=[s for s in loop.starts if s[0] == CONTROLLER],
        inputs=[(CONTROLLER, inp, f"{src}.{out}") for src, out, inp in feeds], inputs_csv=inputs_csv,
        outputs=[o for o in loop.outputs if o[0] == CONTROLLER], init_outputs_csv=None)


def compare(reference_csv: Path, replay_csv: Path, types: Mapping[str, str]) -> tuple[float, float, str, int, list[str]]:
    """(largest command difference, largest other Real difference, its column, rows, problems)
    between the reference's controller outputs and a replay's (``types``: column -> FMI type)."""
    ref_header, ref = _rows(reference_csv)
    header, got = _rows(replay_csv)
    problems = [] if len(ref) == len(got) else [f"rows: the reference has {len(ref)}, the replay {len(got)}"]
    commands, other, worst = 0.0, 0.0, ""
    for i, name in enumerate(header):
        if name == "time" or name in TIMED:
            continue
        j = ref_header.index(name)
        for k in range(min(len(ref), len(got))):
            a, b = ref[k][j], got[k][i]
            if types[name] != "Real":  # integer, Boolean and text outputs: exactly
                if a != b:
                    problems.append(f"{name} row {k}: reference {a!r}, replay {b!r}")
                    break
                continue
            d = abs(float(a) - float(b))
            d = math.inf if math.isnan(d) else d
            if name.startswith(f"{CONTROLLER}.theta_cmd_") or name.startswith(f"{CONTROLLER}.theta_dot_cmd_"):
                commands = max(commands, d)
            elif d > other:
                other, worst = d, name
    if commands > COMMAND_TOLERANCE_RAD:
        problems.append(f"commands differ by {commands:.3g} > {COMMAND_TOLERANCE_RAD:g}")
    return commands, other, worst, min(len(ref), len(got)), problems


def _environment() -> dict[str, str]:
    """The replay's environment: no Python for the native FMU, wine quiet and in the cache's own prefix."""
    from fmu_controller.compiled_function import default_cache_dir

    env = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", "PYTHONPATH")}
    env.setdefault("WINEDEBUG", "-all")
    env.setdefault("WINEPREFIX", str(default_cache_dir() / "wine-prefix"))
    return env


def check_platform(loop: HostPlan, loop_csv: Path, work: Path, target_platform: str,
                   controller_fmu: Path) -> PlatformResult:
    """Replay the reference's controller on ``target_platform`` and compare (see the module docstring)."""
    target = platform(target_platform)
    missing = target.missing_tools()
    if missing:
        return PlatformResult(platform=target.name, skipped=f"not installed: {', '.join(missing)} (Debian: "
                              f"apt-get install {target.debian_compiler} {target.debian_runner})".replace("  ", " "))
    start = time.perf_counter()
    try:
        plan = replay_plan(loop, loop_csv, Path(work) / target.name, target.name, controller_fmu)
    except HostError as exc:  # e.g. the FMU was built without this platform's compiler
        return PlatformResult(platform=target.name, returncode=-1, problems=(str(exc),))
    run = run_host(plan, Path(work) / target.name / "run", env=_environment(), target_platform=target.name,
                   timeout_s=1800.0)
    seconds = time.perf_counter() - start
    problems = [] if run.returncode == 0 else [f"host exit code {run.returncode}: "
                                               + " | ".join(run.log.strip().splitlines()[-4:])]
    if not run.outputs_csv.is_file():
        return PlatformResult(platform=target.name, returncode=run.returncode, seconds=seconds,
                              problems=(*problems, "no outputs CSV"))
    types = {f"{CONTROLLER}.{var}": plan.fmus[0].ref(var)[0] for _, var in plan.outputs}
    commands, other, worst, rows, diffs = compare(loop_csv, run.outputs_csv, types)
    return PlatformResult(platform=target.name, returncode=run.returncode, rows=rows, max_command_diff=commands,
                          max_other_diff=other, worst_other=worst, seconds=seconds, problems=(*problems, *diffs))


def check_platforms(fmu_dir: Path, work: Path, *, platforms: Sequence[str] | None = None,
                    stop_time_s: float = 30.0) -> list[PlatformResult]:
    """The reference loop once, then a replay per platform (default: all of the table, linux64 first)."""
    names = list(platforms) if platforms is not None else list(PLATFORMS)
    from cosim.paper.scenarios import CONTROLLER_FMUS

    loop, loop_csv = reference_loop(fmu_dir, work, stop_time_s=stop_time_s)
    controller_fmu = Path(fmu_dir) / CONTROLLER_FMUS["native"]
    return [check_platform(loop, loop_csv, work, name, controller_fmu) for name in names]


def report_line(r: PlatformResult) -> str:
    """One line per platform: PASS/FAIL/SKIP, the differences, the time."""
    if r.skipped:
        return f"SKIP {r.platform}: {r.skipped}"
    head = "PASS" if r.passed else "FAIL"
    text = (f"{head} {r.platform}: {r.rows} rows, commands differ by at most {r.max_command_diff:.3g} (rad, rad/s), "
            f"other outputs by {r.max_other_diff:.3g} ({r.worst_other or '-'}), {r.seconds:.1f} s")
    return text + "".join(f"\n  {p}" for p in r.problems[:5])
