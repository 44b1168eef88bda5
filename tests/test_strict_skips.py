"""CI's strict mode (tests/strict_skips.py): which skips fail under TENDON_CI_STRICT=1, which stay.

Each case is a small test tree run by pytest in a child process with our hooks, as tests/conftest.py
imports them, so what is checked is the outcome pytest reports and its exit status.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from strict_skips import STRICT_ENV

HERE = Path(__file__).resolve().parent

TREE = {
    "pytest.ini": "[pytest]\n",
    "tests/conftest.py": """
import pytest
from strict_skips import pytest_configure, pytest_make_collect_report, pytest_runtest_makereport

@pytest.fixture
def controller_fmu():
    pytest.skip("TendonMpcNative.fmu is not built here")
""",
    "tests/native/test_native.py": """
import pytest

def test_needs_the_compiler():
    pytest.skip("no C compiler: the native controller cannot be built here")

@pytest.mark.xfail(reason="known", strict=True)
def test_expected_failure():
    assert False
""",
    "tests/other/test_other.py": """
import pytest

def test_without_git():
    pytest.skip("git is not installed")

def test_against_the_controller_fmu(controller_fmu):
    pass

def test_a_c_driver_elsewhere():
    pytest.skip("no C compiler (cc or gcc) on PATH: the C driver cannot be built here")

def test_runs():
    assert True
""",
}


def _run(tmp_path: Path, tree: dict[str, str], strict: str | None) -> subprocess.CompletedProcess:
    for name, text in tree.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    env = {k: v for k, v in os.environ.items() if k != STRICT_ENV}
    env["PYTHONPATH"] = os.pathsep.join([str(HERE), env.get("PYTHONPATH", "")])
    if strict is not None:
        env[STRICT_ENV] = strict
    return subprocess.run([sys.executable, "-m", "pytest", "-rA", "-p", "no:cacheprovider", "tests"], cwd=tmp_path,
                          env=env, capture_output=True, text=True, timeout=120)


def _outcomes(out: str) -> dict[str, str]:
    """test name -> PASSED/FAILED/ERROR/XFAIL, from pytest's -rA summary lines (a skip's names its line)."""
    found = {}
    for line in out.splitlines():
        word, _, rest = line.partition(" ")
        if word in ("PASSED", "FAILED", "ERROR", "XFAIL") and "::" in rest:
            found[rest.split(" - ")[0].split("::")[-1]] = word
    return found


def test_without_strict_mode_every_skip_stays_a_skip_with_its_reason(tmp_path):
    done = _run(tmp_path, TREE, strict=None)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "no C compiler: the native controller cannot be built here" in done.stdout
    assert "4 skipped" in done.stdout and "1 passed" in done.stdout and "1 xfailed" in done.stdout


def test_strict_mode_fails_native_controller_fmu_and_no_compiler_skips_only(tmp_path):
    done = _run(tmp_path, TREE, strict="1")
    assert done.returncode == 1, done.stdout + done.stderr
    out = _outcomes(done.stdout)
    assert out["test_needs_the_compiler"] == "FAILED"
    assert out["test_against_the_controller_fmu"] == "ERROR"  # the fixture's skip, in set-up
    assert out["test_a_c_driver_elsewhere"] == "FAILED"
    assert out["test_runs"] == "PASSED"
    assert "SKIPPED [1] tests/other/test_other.py:5: git is not installed" in done.stdout  # any other skip stays
    assert out["test_expected_failure"] == "XFAIL"
    # the failure keeps the skip's reason and says what to do
    assert f"skipped with {STRICT_ENV}=1, where it must run: Skipped: no C compiler: the native" in done.stdout
    assert "TendonMpcNative.fmu is not built here" in done.stdout


def test_strict_mode_fails_a_native_module_skipped_as_a_whole(tmp_path):
    tree = {**TREE, "tests/native/test_module.py": 'import pytest\npytest.importorskip("no_such_module_here")\n'}
    assert _run(tmp_path, tree, strict="0").returncode == 0
    done = _run(tmp_path, tree, strict="1")
    assert done.returncode != 0
    assert "module tests/native/test_module.py skipped with TENDON_CI_STRICT=1" in done.stdout
    assert "no_such_module_here" in done.stdout


def test_a_value_other_than_0_or_1_stops_the_run(tmp_path):
    done = _run(tmp_path, TREE, strict="yes")
    assert done.returncode == 4, done.stdout + done.stderr  # pytest's usage error
    assert "TENDON_CI_STRICT: expected 0 or 1 (or unset), got 'yes'" in done.stderr


@pytest.mark.parametrize("nodeid, fixtures, must", [
    ("tests/native/test_qp.py::test_x", (), True),
    ("tests/cosim/test_sweep_cluster.py::test_x", (), True),
    ("tests/cosim/test_sweep.py::test_x", (), False),
    ("tests/reliability/test_r.py::test_x[TendonMpcNative]", ("controller_fmu", "tmp_path"), True),
])
def test_which_tests_must_run(nodeid, fixtures, must):
    from strict_skips import must_run

    assert must_run(nodeid, fixtures) is must
