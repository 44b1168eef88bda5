"""Our C importer (cosim.tools.c_host) and ``cosim check --host c`` (cosim.tools.host_check).

The host is compiled with the system C compiler; every FMU is run through it and compared with
the fmpy master. A host run that crashes at unload or exit shows as a negative return code (a
signal), so "exit 0" asserts the whole lifecycle: instantiate, initialize, step, terminate, free,
unload, process exit.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import zipfile
from pathlib import Path

import pytest

from cosim.tools.c_host import HostPlan, build_host, extract_fmu, run_host
from cosim.core.errors import ConfigError, HostError
from cosim.core.paths import REPO_ROOT
from cosim.tools.host_check import (HIL_STATE_COLUMNS, cases, check_c_host, compare_runs, plan_from_system, run_case)
from cosim.core.system import load_system

SYSTEMS = REPO_ROOT / "systems"
pytestmark = pytest.mark.slow


def _case(name: str):
    return next(c for c in cases(robot_port=0) if c.name == name)


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def test_every_fmu_carries_our_native_library_not_pythonfmus(project_fmus):
    for fmu in sorted(project_fmus.glob("*.fmu")):
        if fmu.stem.startswith("TendonMpcNative"):  # no Python at all: tests/native/test_native_fmu*.py
            continue
        with zipfile.ZipFile(fmu) as zf:
            manifest = json.loads(zf.read("resources/bundle.json"))
            binary = zf.read(f"binaries/linux64/{fmu.stem}.so")
        assert manifest["native_library"].startswith(f"fmi2_pyslave_{fmu.stem}_"), fmu.name
        assert b"pythonfmu::PyState" not in binary  # pythonfmu's library has this class; ours none


@pytest.mark.parametrize("name", ["plant", "controller", "loop-gauss-seidel", "loop-jacobi", "loop-jacobi-exchanged",
                                  "controller-native", "loop-native"])
def test_the_c_host_agrees_with_the_fmpy_master_and_exits_0(name, project_fmus, tmp_path):
    case = _case(name)
    if "native" in name and not (project_fmus / "TendonMpcNative.fmu").is_file():
        pytest.skip("no C compiler: TendonMpcNative.fmu is not built here")
    result = run_case(name, case.system(project_fmus), tmp_path, noisy=case.noisy, only=case.only, repeat=2,
                      without_python=case.without_python)
    assert result.passed, result.problems
    assert result.clean_exits == 2 and result.max_diff <= 1e-9
    rows = _rows(tmp_path / "host" / "outputs.csv")
    assert len(rows) == result.rows == case.system(project_fmus).experiment.n_steps + 1
    if name != "plant":  # the controller really planned in the host: a command and a path speed
        assert all(r["controller.cmd_valid"] == "1" for r in rows[2:])
        assert max(float(r["controller.s"]) for r in rows) > 0.1


def test_exchange_after_init_makes_the_first_jacobi_step_plan(project_fmus, tmp_path):
    """Jacobi without the exchange: the controller's first step sees state_valid false and holds;
    with it (OMSimulator's way) the first step already plans from theta0."""
    plain = _case("loop-jacobi").system(project_fmus)
    exchanged = _case("loop-jacobi-exchanged").system(project_fmus)
    first = {}
    for label, system in (("plain", plain), ("exchanged", exchanged)):
        plan = plan_from_system(system, tmp_path / label)
        run = run_host(dataclasses.replace(plan, steps=3), tmp_path / label)
        assert run.returncode == 0, run.log
        first[label] = _rows(run.outputs_csv)[1]
    assert first["plain"]["controller.cmd_valid"] == "0"
    assert first["exchanged"]["controller.cmd_valid"] == "1"
    assert float(first["exchanged"]["controller.s"]) > 0.0


def test_exchange_after_init_is_refused_with_gauss_seidel(project_fmus):
    system = load_system(SYSTEMS / "test2.toml", stop_time_s=1.0, fmu_dir=project_fmus)
    with pytest.raises(ConfigError, match="exchange_after_init: expected only with coupling"):
        dataclasses.replace(system.experiment, exchange_after_init=True)


def test_the_hil_adapter_in_the_c_host_agrees_with_the_master_on_the_robot_state(project_fmus, tmp_path):
    results = check_c_host(project_fmus, tmp_path, names=["hil"])
    assert [r.name for r in results] == ["hil"]
    assert results[0].passed, results[0].problems
    rows = _rows(tmp_path / "hil" / "host" / "outputs.csv")
    assert all(r["plant.state_valid"] == "1" for r in rows[1:])
    assert set(HIL_STATE_COLUMNS) <= set(rows[0])


def test_the_exit_code_is_the_first_non_ok_status(project_fmus, tmp_path):
    """A 20 ms step is refused by the plant with fmi2Error: the host stops there and exits 3,
    keeping the rows written before (row 0), and still unloads cleanly (no signal)."""
    system = load_system(SYSTEMS / "plant_demo.toml", stop_time_s=1.0, fmu_dir=project_fmus)
    plan = dataclasses.replace(plan_from_system(system, tmp_path), step_s=0.02)
    run = run_host(plan, tmp_path)
    assert run.returncode == 3, run.log
    assert "fmi2DoStep returned fmi2Error" in run.log and "step_size: expected 0.01 s" in run.log
    assert len(_rows(run.outputs_csv)) == 1


def test_a_bad_plan_is_a_host_error_naming_the_line(tmp_path, project_fmus):
    fmu = extract_fmu(project_fmus / "MicroIgesPlant.fmu", "plant", tmp_path)
    plan = HostPlan(fmus=[fmu], steps=1)
    (tmp_path / "plan.tsv").write_text(plan.text() + "frobnicate\t1\n")
    import subprocess

    from cosim.tools.c_host import host_environment

    done = subprocess.run([str(build_host()), str(tmp_path / "plan.tsv")], capture_output=True, text=True,
                          env=host_environment(), timeout=60)
    assert done.returncode == 10 and "cannot read 'frobnicate'" in done.stderr


def test_plans_refuse_what_the_host_cannot_do(project_fmus, tmp_path):
    fmu = extract_fmu(project_fmus / "MicroIgesPlant.fmu", "plant", tmp_path)
    with pytest.raises(HostError, match="exchange_after_init: expected only with coupling 'jacobi'"):
        HostPlan(fmus=[fmu], steps=1, exchange_after_init=True)
    with pytest.raises(HostError, match="no variable 'nope'"):
        HostPlan(fmus=[fmu], steps=1, outputs=[("plant", "nope")]).text()
    jacobi = load_system(SYSTEMS / "plant_demo.toml", stop_time_s=1.0, fmu_dir=project_fmus, coupling="jacobi")
    with pytest.raises(HostError, match="schedule 'command' feeds 'plant'"):
        plan_from_system(jacobi, tmp_path / "j")


def test_compare_runs_finds_a_difference_a_missing_row_and_a_text_mismatch(tmp_path):
    master, host = tmp_path / "m.csv", tmp_path / "h.csv"
    master.write_text("time [s],a.x [rad],a.n [1],a.r [1]\n0.0,1.0,3,\"ok\"\n0.01,2.0,3,\"ok\"\n")
    host.write_text("time,a.x,a.n,a.r\n0,1.0,3,\"ok\"\n0.01,2.000001,3,\"ok\"\n")
    worst, rows, problems = compare_runs(master, host)
    assert rows == 2 and worst == pytest.approx(1e-6) and "a.x row 1" in problems[0]
    assert compare_runs(master, host, noisy=["a.x"])[2] == []
    host.write_text("time,a.x,a.n,a.r\n0,1.0,3,\"ok\"\n")
    assert "rows: the master logged 2, the host 1" in compare_runs(master, host)[2]
    host.write_text("time,a.x,a.n,a.r\n0,1.0,3,\"no\"\n0.01,2.0,3,\"ok\"\n")
    assert any("a.r row 0" in p for p in compare_runs(master, host)[2])


@pytest.mark.parametrize("final_step_s, code", [(6.2e-14, 0), (0.005, 3)])
def test_an_importers_rounding_of_the_last_step_is_a_no_op_other_sizes_fail(final_step_s, code, project_fmus,
                                                                             tmp_path):
    """OMSimulator ended a run with a 6.2e-14 s step: taken as a no-op (exit 0); 5 ms is refused."""
    system = _case("loop-gauss-seidel").system(project_fmus)
    plan = dataclasses.replace(plan_from_system(system, tmp_path), steps=5, final_step_s=final_step_s)
    run = run_host(plan, tmp_path)
    assert run.returncode == code, run.log
    if code:
        assert "fmi2DoStep returned fmi2Error" in run.log


def test_a_hil_adapter_without_a_robot_fails_initialization_with_fmi2error_and_exits_cleanly(project_fmus, tmp_path):
    system = _case("hil").system(project_fmus)
    plan = dataclasses.replace(plan_from_system(system, tmp_path), steps=2)
    # port 9 (discard): nothing answers there
    plan = dataclasses.replace(plan, starts=[*plan.starts, ("plant", "port", 9), ("plant", "connect_timeout", 0.2)])
    run = run_host(plan, tmp_path)
    assert run.returncode == 3, run.log  # fmi2Error, not a signal
    assert "fmi2ExitInitializationMode returned fmi2Error" in run.log and "no STATE from the robot" in run.log
    assert "fmi2_host: unloaded" in run.log
