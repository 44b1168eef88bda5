"""The native controller under AddressSanitizer and UndefinedBehaviorSanitizer, on a replayed loop.

The native core runs behind TendonMpcNative.fmu on every host it ships for, so a memory error in
it is a defect of every run there. Here TendonMpcNative.fmu is built with ``-fsanitize=address,undefined`` (every part: our C,
the generated code, DAQP; every report fatal) and stepped by our C importer, built with the same
flags, through 1000 steps of test 2: the measurements the plant gave the ordinary native FMU in a
closed loop, replayed from a CSV. No Python is in that process (an instrumented library cannot be
loaded into an uninstrumented interpreter without preloading the sanitizer runtime), so
LeakSanitizer checks the FMU's lifecycle too. Any report makes the host exit nonzero and fails
the test; the replay must also give the recorded commands, so the run is the controller's real
work and not an early halt.

Cost (measured on 2 cores at load 6-8): the instrumented build 12 s of CPU (35 s wall; -O0, horizon
10 only), the recorded loop ~3 s, the replay ~5 s; the ordinary FMUs come from the session's build.
"""

from __future__ import annotations

import csv
import os
import subprocess
from pathlib import Path

import pytest

from cosim.core.paths import REPO_ROOT
from cosim.tools.c_host import HostPlan, build_host, extract_fmu, run_host
from cosim.tools.host_check import TIMING_COLUMNS, compare_runs

pytestmark = pytest.mark.slow

REPLAY_S = 10.0  # 1000 steps of 10 ms
HORIZON = 10  # test 2's (the default): the only one compiled into the instrumented build
#: Every report is fatal (also set at build); leaks are reported at exit; a use after return is
#: looked for too. ASan's own exit code is 1, LeakSanitizer's 23.
SANITIZER_ENV = {"ASAN_OPTIONS": "detect_leaks=1:halt_on_error=1:detect_stack_use_after_return=1",
                 "UBSAN_OPTIONS": "print_stacktrace=1:halt_on_error=1"}
REPORT_MARKS = ("AddressSanitizer", "LeakSanitizer", "runtime error:")


def _sanitizer_env() -> dict[str, str]:
    """The host's environment: no Python (no LD_PRELOAD, no PYTHONPATH), the sanitizers' options."""
    env = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", "PYTHONPATH", "ASAN_OPTIONS",
                                                             "UBSAN_OPTIONS")}
    return {**env, **SANITIZER_ENV}


def _load_test2(fmu_dir: Path):
    from cosim.core.system import load_system

    return load_system(REPO_ROOT / "systems" / "test2.toml", stop_time_s=REPLAY_S, fmu_dir=fmu_dir,
                       fmus={"controller": "TendonMpcNative.fmu"})


def _rows(path: Path) -> list[dict[str, str]]:
    with Path(path).open(newline="") as f:
        return [{k.split(" [")[0]: v for k, v in row.items()} for row in csv.DictReader(f)]


def _number(text: str) -> str:
    return {"True": "1", "False": "0"}.get(text, text)


@pytest.fixture(scope="module")
def recorded(native_fmu, tmp_path_factory):
    """Test 2 for REPLAY_S through the master: the ordinary native FMU and the plant FMU."""
    from cosim.core.isolation import run_in_subprocess
    from cosim.core.master import run_system

    system = _load_test2(native_fmu.parent)
    out = tmp_path_factory.mktemp("recorded")
    run_in_subprocess(run_system, system, out, realtime_priority=False)
    return system, out / "trajectory.csv"


@pytest.fixture(scope="module")
def sanitized(native_fmu, tmp_path_factory) -> tuple[Path, Path]:
    """(the instrumented TendonMpcNative.fmu, the instrumented C host)."""
    from cosim.packaging.native_fmu import build_native_fmu

    outcome = build_native_fmu(tmp_path_factory.mktemp("sanitized"), sanitize=True, horizons=(HORIZON,))
    assert outcome.path is not None and not outcome.problems, outcome
    return outcome.path, build_host(sanitize=True)


def replay_plan(system, trajectory: Path, fmu: Path, work: Path) -> HostPlan:
    """The controller alone, its parameters as in ``system``, its inputs the plant's outputs of the
    recorded ``trajectory`` (row k is what it stepped on at step k, row 0 at initialization)."""
    controller = next(c for c in system.components if c.name == "controller")
    fed = [(c.source.variable, c.target.variable) for c in system.connections
           if c.source.component == "plant" and c.target.component == "controller"]
    rows = _rows(trajectory)
    work.mkdir(parents=True, exist_ok=True)
    inputs_csv = work / "replayed_inputs.csv"
    with inputs_csv.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow([f"plant.{src}" for src, _ in fed])
        # the host sets CSV row 0 before leaving initialization and row k+1 before step k; the
        # master stepped the controller first, on the plant's outputs of the step before (row k),
        # and initialized it first too, on the plant's outputs before its own initialization: zero
        for row in [{f"plant.{src}": "0" for src, _ in fed}, *rows[:-1]]:
            w.writerow([_number(row[f"plant.{src}"]) for src, _ in fed])
    host_fmu = extract_fmu(fmu, "controller", work / "fmus")
    outputs = [("controller", v.name) for v in controller.interface.variables.values() if v.causality == "output"]
    return HostPlan(fmus=[host_fmu], steps=system.experiment.n_steps, step_s=system.experiment.step_s,
                    stop_time_s=system.experiment.stop_time_s, starts=[("controller", k, v) for k, v in
                                                                       controller.parameters.items()],
                    inputs=[("controller", dst, f"plant.{src}") for src, dst in fed], inputs_csv=inputs_csv,
                    outputs=outputs)


def test_the_sanitizers_report_and_fail_a_program_here(tmp_path):
    """The flags and the options are live on this machine: an out-of-bounds write is caught."""
    from cosim.packaging.native_fmu import SANITIZE_FLAGS
    from tests.native.native_lib import compiler  # skips without one

    source = tmp_path / "oob.c"
    source.write_text("#include <stdlib.h>\nint main(void) { volatile int *a = malloc(4 * sizeof *a);"
                      " a[4] = 1; free((void *)a); return 0; }\n")
    subprocess.run([compiler(), *SANITIZE_FLAGS, str(source), "-o", str(tmp_path / "oob")], check=True, timeout=120)
    done = subprocess.run([str(tmp_path / "oob")], capture_output=True, text=True, env=_sanitizer_env(), timeout=60)
    assert done.returncode != 0 and any(m in done.stderr for m in REPORT_MARKS), done.stderr


def test_the_instrumented_build_links_the_sanitizer_runtimes(sanitized):
    import zipfile

    from cosim.packaging.binary_check import needed_libraries
    from cosim.packaging.platforms import LINUX64

    fmu, _ = sanitized
    with zipfile.ZipFile(fmu) as zf:
        assert [n for n in zf.namelist() if n.startswith("binaries/")] == ["binaries/linux64/TendonMpcNative.so"]
        library = Path(zf.extract("binaries/linux64/TendonMpcNative.so", fmu.parent / "unzipped"))
    names = [Path(n).name for n in needed_libraries(library, LINUX64)]
    assert any(n.startswith("libasan.so") for n in names) and any(n.startswith("libubsan.so") for n in names)


def test_a_thousand_replayed_steps_give_no_sanitizer_report_and_the_recorded_commands(recorded, sanitized,
                                                                                      tmp_path):
    system, trajectory = recorded
    fmu, host = sanitized
    run = run_host(replay_plan(system, trajectory, fmu, tmp_path), tmp_path, exe=host, env=_sanitizer_env(),
                   timeout_s=300)
    reports = [line for line in run.log.splitlines() if any(m in line for m in REPORT_MARKS)]
    assert run.returncode == 0 and not reports, f"host exit {run.returncode}:\n{run.log[-6000:]}"
    worst, rows, problems = compare_runs(trajectory, run.outputs_csv, noisy=TIMING_COLUMNS)
    assert rows == system.experiment.n_steps + 1 == 1001 and not problems, (worst, problems[:5])
    replayed = _rows(run.outputs_csv)
    # the controller planned all along: commands valid, the path speed up, no fault
    assert all(r["controller.cmd_valid"] == "1" for r in replayed[2:])
    assert float(replayed[-1]["controller.s"]) > 0.2 and all(r["controller.fault"] == "0" for r in replayed)
