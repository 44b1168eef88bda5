"""CLI runs end with the command's exit code and complete files, never pythonfmu's exit crash.

A process that loaded several pythonfmu FMUs may abort at interpreter exit (exit 134); the CLI
flushes and leaves with os._exit. Each run here is a fresh ``python -m cosim run`` process.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent / "fixtures"))

from cosim_fixture_build import build_fixture_fmus, write_system  # noqa: E402

from cosim.core.paths import REPO_ROOT  # noqa: E402
from cosim.core.isolation import run_in_subprocess  # noqa: E402
from cosim.core.master import run_system  # noqa: E402
from cosim.core.system import load_system  # noqa: E402

RUNS = 5
STOP_S = 0.3


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cosim", *args], cwd=REPO_ROOT, capture_output=True,
                          text=True, timeout=120)


@pytest.fixture(scope="module")
def system_and_fmu_dir(tmp_path_factory) -> tuple[Path, Path]:
    """systems/plant_demo.toml with the project's FMUs freshly built by ``python -m cosim build``."""
    tmp = tmp_path_factory.mktemp("iso")
    done = _cli("build", "--out", str(tmp / "fmus"))
    assert done.returncode == 0, done.stdout + done.stderr
    return REPO_ROOT / "systems" / "plant_demo.toml", tmp / "fmus"


def test_cli_runs_exit_zero_with_complete_csv(system_and_fmu_dir, tmp_path):
    system, fmu_dir = system_and_fmu_dir
    n_steps = round(STOP_S / 0.01)
    for i in range(RUNS):
        out = tmp_path / f"run{i}"
        done = _cli("run", str(system), "--out", str(out), "--stop-time", str(STOP_S),
                    "--fmu-dir", str(fmu_dir), "--quiet")
        assert done.returncode == 0, f"run {i}: exit {done.returncode}\n{done.stderr[-2000:]}"
        with (out / "trajectory.csv").open(newline="") as f:
            rows = list(csv.reader(f))
        assert len(rows) == 1 + n_steps + 1  # header, t_0, one per step
        assert float(rows[-1][0]) == n_steps * 0.01
        assert all(len(r) == len(rows[0]) for r in rows)
        assert json.loads((out / "run.json").read_text())["status"] == "completed"


def test_config_error_exit_code_is_2(system_and_fmu_dir, tmp_path):
    system, fmu_dir = system_and_fmu_dir
    done = _cli("run", str(system), "--out", str(tmp_path / "x"), "--fmu-dir", str(fmu_dir),
                "--set", "nosuch.p=1", "--quiet")
    assert done.returncode == 2 and "no component 'nosuch'" in done.stderr


def _run_fixture(toml: str, out: str):
    return run_system(load_system(toml), Path(out))


def test_run_in_subprocess_returns_the_result(tmp_path):
    fmus = build_fixture_fmus(tmp_path / "fmus")
    toml = write_system(tmp_path, fmus, stop=0.1)
    result = run_in_subprocess(_run_fixture, str(toml), str(tmp_path / "out"))
    assert result.completed and result.steps == 10 and result.csv_path.is_file()


def test_a_child_imports_the_project_not_an_fmus_partial_copy_left_on_sys_path(tmp_path, monkeypatch):
    """An FMU loaded in this process leaves its resources folder first on sys.path; HilAdapter's
    holds a ``cosim`` with only ``cosim.hil`` in it. A spawned child must still find the project."""
    resources = tmp_path / "resources"
    (resources / "cosim").mkdir(parents=True)
    # a child that imported this copy would die here: the test then fails with CosimError
    (resources / "cosim" / "__init__.py").write_text("raise ImportError('an FMU copy of cosim was imported')\n")
    (resources / "slavemodule.txt").write_text("adapter_fmu")
    monkeypatch.syspath_prepend(str(resources))
    fmus = build_fixture_fmus(tmp_path / "fmus")
    toml = write_system(tmp_path, fmus, stop=0.05)
    result = run_in_subprocess(_run_fixture, str(toml), str(tmp_path / "out"))
    assert result.completed and result.steps == 5
    assert sys.path[0] == str(resources)  # the parent's path is given back as it was
