"""The master steps real FMUs: Gauss–Seidel exchange, exact time, CSV and run.json on every path."""

from __future__ import annotations

import csv
import json
import os
import sys
import tempfile
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent / "fixtures"))

from cosim_fixture_build import build_fixture_fmus, write_system  # noqa: E402

from cosim.core import master, supervision, units  # noqa: E402
from cosim.core.errors import ConfigError, FmiCallError, RunFailed  # noqa: E402
from cosim.core.master import run_system  # noqa: E402
from cosim.core.system import load_system  # noqa: E402

DT = 0.01


@pytest.fixture(scope="module")
def fmus(tmp_path_factory) -> dict[str, Path]:
    return build_fixture_fmus(tmp_path_factory.mktemp("fmus"))


def _rows(path: Path) -> tuple[list[str], list[list[str]]]:
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], rows[1:]


@pytest.fixture()
def private_tmp(tmp_path, monkeypatch) -> Path:
    """Route the master's extraction directories to a folder the test can inspect."""
    d = tmp_path / "tmpdirs"
    d.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(d))
    return d


def test_closed_loop_log_matches_the_models(fmus, tmp_path, private_tmp):
    system = load_system(write_system(tmp_path, fmus, stop=0.5))
    result = run_system(system, tmp_path / "out")
    assert result.completed and result.steps == 50
    header, rows = _rows(result.csv_path)
    assert header == ["time [s]", "cmd.u [rad/s]", "integ.y [rad]", "integ.steps [1]",
                      "integ.saturated [1]", "integ.mark [1]", "ctl.u [rad/s]"]
    assert len(rows) == result.steps + 1
    times = [float(r[0]) for r in rows]
    assert times == [k * DT for k in range(51)]  # from the step counter, not accumulated
    assert times[-1] == 50 * DT and times[-1] != sum([DT] * 50)
    col = {h.split(" ")[0]: [float(r[i]) for r in rows] for i, h in enumerate(header)}
    assert col["integ.y"][0] == 0.5  # parameter y0 applied before initialization
    for k in range(50):
        # order cmd -> integ -> ctl: integ steps with the schedule value at t_{k+1}
        u = 1.0 + min((k + 1) * DT, 0.2) / 0.2
        assert col["cmd.u"][k + 1] == pytest.approx(u, abs=1e-12)
        assert col["integ.y"][k + 1] == pytest.approx(col["integ.y"][k] + 2.0 * u * DT, abs=1e-12)
        # ctl runs after integ in the same step: it sees this step's y
        assert col["ctl.u"][k + 1] == pytest.approx(-3.0 * col["integ.y"][k + 1], abs=1e-12)
        assert col["integ.steps"][k + 1] == k + 1
    assert json.loads(result.run_json_path.read_text())["status"] == "completed"
    assert os.listdir(private_tmp) == []  # extraction dirs removed
    assert units.LOG_ROUTES == {}


def test_order_decides_who_sees_the_previous_step(fmus, tmp_path):
    path = write_system(tmp_path, fmus, stop=0.1)
    path.write_text(path.read_text().replace('order = ["cmd", "integ", "ctl"]', 'order = ["cmd", "ctl", "integ"]'))
    result = run_system(load_system(path), tmp_path / "out")
    header, rows = _rows(result.csv_path)
    y = [float(r[header.index("integ.y [rad]")]) for r in rows]
    u = [float(r[header.index("ctl.u [rad/s]")]) for r in rows]
    assert all(u[k + 1] == pytest.approx(-3.0 * y[k], abs=1e-12) for k in range(10))


def test_jacobi_coupling_steps_everyone_on_the_previous_values_from_zero(fmus, tmp_path):
    path = write_system(tmp_path, fmus, stop=0.1)
    result = run_system(load_system(path, coupling="jacobi"), tmp_path / "out")
    header, rows = _rows(result.csv_path)
    col = {h.split(" ")[0]: [float(r[i]) for r in rows] for i, h in enumerate(header)}
    for k in range(10):
        # step k sees the values logged at row k, except step 0, which sees 0 (nothing exchanged yet)
        u = col["cmd.u"][k] if k else 0.0
        y = col["integ.y"][k] if k else 0.0
        assert col["integ.y"][k + 1] == pytest.approx(col["integ.y"][k] + 2.0 * u * DT, abs=1e-12)
        assert col["ctl.u"][k + 1] == pytest.approx(-3.0 * y, abs=1e-12)
    assert col["integ.y"][1] == col["integ.y"][0] == 0.5 and col["ctl.u"][1] == 0.0
    with pytest.raises(ConfigError, match=r"experiment\.coupling: expected one of \['gauss-seidel', 'jacobi'\], got 'gs'"):
        load_system(path, coupling="gs")


class _Boom:
    def __init__(self, at: int) -> None:
        self.at, self.ended = at, None

    def on_start(self, run):
        pass

    def on_step(self, step, t_s, values):
        if step == self.at:
            raise RuntimeError("observer gave up")

    def on_end(self, result):
        self.ended = result


def test_observer_failure_keeps_rows_and_marks_run_failed(fmus, tmp_path, private_tmp):
    boom = _Boom(at=30)
    with pytest.raises(RunFailed) as err:
        run_system(load_system(write_system(tmp_path, fmus, stop=1.0)), tmp_path / "out", observers=[boom])
    result = err.value.result
    assert isinstance(err.value.__cause__, RuntimeError)
    assert result.steps == 30 and boom.ended is result
    status = json.loads(result.run_json_path.read_text())
    assert status["status"].startswith("failed: RuntimeError: observer gave up") and status["steps"] == 30
    _, rows = _rows(result.csv_path)
    assert len(rows) == 31 and float(rows[-1][0]) == 30 * DT  # every row up to the failure
    assert os.listdir(private_tmp) == []


def test_fmu_failure_names_component_and_carries_its_log(fmus, tmp_path, private_tmp):
    system = load_system(write_system(tmp_path, fmus), overrides=["integ.fail_at_step=12"])
    with pytest.raises(RunFailed) as err:
        run_system(system, tmp_path / "out")
    cause = err.value.__cause__
    assert isinstance(cause, FmiCallError)
    assert cause.component == "integ" and cause.function == "fmi2DoStep" and cause.status == 3  # fmi2Error
    assert cause.time_s == 12 * DT
    assert any("injected failure at t=0.12" in m for m in cause.messages)
    assert err.value.result.steps == 12
    assert json.loads(err.value.result.run_json_path.read_text())["status"].startswith("failed: FmiCallError")
    assert os.listdir(private_tmp) == []
    assert units.LOG_ROUTES == {}


def test_a_second_run_in_the_same_process_works(fmus, tmp_path):
    for i in range(2):
        result = run_system(load_system(write_system(tmp_path, fmus, stop=0.05)), tmp_path / f"out{i}")
        assert result.completed and result.steps == 5


def test_stop_when_ends_the_run_at_the_first_step_it_holds(fmus, tmp_path):
    path = write_system(tmp_path, fmus, stop=2.0)
    path.write_text(path.read_text().replace("[experiment]\n", '[experiment]\nstop_when = "integ.y >= 1.0"\n'))
    result = run_system(load_system(path), tmp_path / "out")
    assert result.completed and result.n_steps == 200 and 0 < result.steps < 200
    assert result.csv_path.name == "trajectory.csv"
    header, rows = _rows(result.csv_path)
    y = [float(r[header.index("integ.y [rad]")]) for r in rows]
    assert len(rows) == result.steps + 1
    assert y[-1] >= 1.0 and all(v < 1.0 for v in y[:-1])  # stopped at the first row that holds
    status = json.loads(result.run_json_path.read_text())
    assert status["status"] == "completed" and status["stop_when"] == "integ.y >= 1"
    assert status["stop_reason"].startswith("stop_when integ.y >= 1 met at t = ")
    assert f"(step {result.steps} of 200)" in status["stop_reason"]


def test_without_stop_when_the_reason_is_the_stop_time(fmus, tmp_path):
    result = run_system(load_system(write_system(tmp_path, fmus, stop=0.05)), tmp_path / "out")
    assert result.stop_reason == "stop time reached"
    assert json.loads(result.run_json_path.read_text())["stop_reason"] == "stop time reached"


# --- supervised stop (a component's fault / fault_reason / halted outputs) -----------------------

from cosim_fixture_build import build_supervised_fmu, system_toml  # noqa: E402



@pytest.fixture(scope="module")
def supervised_fmu(tmp_path_factory) -> Path:
    return build_supervised_fmu(tmp_path_factory.mktemp("sup_fmu"))


def _supervised_system(tmp_path: Path, fmus, sup: Path, *, stop=1.0, fault_at=20, halt=3) -> Path:
    path = tmp_path / "sup.toml"
    path.write_text(system_toml(stop=stop, integ=fmus["CosimFixtureIntegrator"], last="sup", last_fmu=sup,
                                last_parameters=f"fault_at_step = {fault_at}, halt_steps = {halt}, code = 4",
                                integ_parameters=""))
    return path


def test_a_fault_output_stops_the_run_once_the_component_has_halted(fmus, supervised_fmu, tmp_path):
    path = _supervised_system(tmp_path, fmus, supervised_fmu)
    with pytest.raises(RunFailed) as err:
        run_system(load_system(path), tmp_path / "out")
    result = err.value.result
    assert isinstance(err.value.__cause__, supervision.SupervisedStop)
    # fault first seen in the row at t = 0.20 (20th step), halted 3 steps later: the run keeps stepping to it
    assert result.steps == 23
    stop = result.supervised_stop
    assert stop["component"] == "sup" and stop["code"] == 4
    assert stop["t_fault_s"] == pytest.approx(0.20) and stop["t_halted_s"] == pytest.approx(0.23)
    assert stop["reason"].startswith("test fault, y = ") and stop["reason"].endswith("at t = 0.20 s")
    doc = json.loads(result.run_json_path.read_text())
    assert doc["status"] == f"failed: supervised stop: {stop['reason']}"
    assert doc["supervised_stop"] == stop and doc["steps"] == 23
    header, rows = _rows(result.csv_path)
    assert len(rows) == 24  # CSV complete: t_0 and every step through the halt
    col = {h.split(" ")[0]: [r[i] for r in rows] for i, h in enumerate(header)}
    assert col["sup.fault"][20] == "4" and col["sup.fault"][19] == "0"
    assert col["sup.halted"][-1] == "1" and col["sup.halted"][-2] == "0"
    assert col["sup.fault_reason"][20] == stop["reason"] and "," in stop["reason"]  # quoted cell, read back whole
    assert [float(v) for v in col["sup.v"][20:]] == [3.0, 2.0, 1.0, 0.0]


def test_a_fault_that_never_halts_ends_after_the_grace_time_and_beats_the_stop_time(fmus, supervised_fmu, tmp_path):
    path = _supervised_system(tmp_path, fmus, supervised_fmu, halt=-1)
    with pytest.raises(RunFailed) as err:
        run_system(load_system(path), tmp_path / "a", fault_grace_s=0.1)
    rec = err.value.result.supervised_stop
    assert err.value.result.steps == 30 and rec["t_halted_s"] is None and rec["t_fault_s"] == pytest.approx(0.2)
    assert "not halted within 0.1 s" in str(err.value.__cause__)
    # the stop time comes during the grace time: still a supervised stop, not "completed"
    with pytest.raises(RunFailed) as err:
        run_system(load_system(_supervised_system(tmp_path, fmus, supervised_fmu, stop=0.22, halt=-1)), tmp_path / "b")
    assert err.value.result.steps == 22 and err.value.result.supervised_stop["t_halted_s"] is None
    assert json.loads(err.value.result.run_json_path.read_text())["status"].startswith("failed: supervised stop: ")


def test_no_fault_no_supervised_stop(fmus, supervised_fmu, tmp_path):
    result = run_system(load_system(_supervised_system(tmp_path, fmus, supervised_fmu, stop=0.1, fault_at=-1)),
                        tmp_path / "out")
    assert result.completed and result.supervised_stop is None
    assert "supervised_stop" not in json.loads(result.run_json_path.read_text())


def test_cli_run_exits_3_on_a_supervised_stop_and_prints_the_reason(fmus, supervised_fmu, tmp_path, capsys):
    from cosim import cli

    path = _supervised_system(tmp_path, fmus, supervised_fmu, stop=0.5)
    code = cli.main(["run", str(path), "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err
    assert code == cli.EXIT_SUPERVISED_STOP == 3
    assert "supervised stop: test fault, y = " in err and str(tmp_path / "out" / "trajectory.csv") in err


# --- stall injection -----------------------------------------------------------------------------

def test_inject_stall_sleeps_every_period_of_simulated_time_and_is_counted(fmus, tmp_path, monkeypatch):
    slept: list[float] = []
    monkeypatch.setattr(master.time, "sleep", slept.append)  # the master stalls through time.sleep
    stall = supervision.StallInjection.parse("0.15,0.05")
    result = run_system(load_system(write_system(tmp_path, fmus, stop=0.2)), tmp_path / "out", inject_stall=stall)
    assert result.completed and slept == [0.15, 0.15, 0.15]  # before the steps at 0.05, 0.10, 0.15 s
    doc = json.loads(result.run_json_path.read_text())["injected_stalls"]
    assert doc["count"] == 3 and doc["duration_s"] == 0.15 and doc["period_s"] == 0.05


@pytest.mark.parametrize("text, message", [
    ("0.15", r"expected DURATION_S,PERIOD_S \(two numbers, e\.g\. 0\.15,3\), got '0\.15'"),
    ("a,3", r"expected DURATION_S,PERIOD_S"),
    ("-1,3", r"--inject-stall duration_s: expected a positive number of seconds, got -1\.0"),
    ("0.1,nan", r"--inject-stall period_s: expected a positive number of seconds, got nan"),
])
def test_inject_stall_rejects_bad_values(text, message):
    with pytest.raises(ConfigError, match=message):
        supervision.StallInjection.parse(text)


def test_inject_stall_period_must_be_whole_steps(fmus, tmp_path, capsys):
    from cosim import cli

    with pytest.raises(ConfigError, match=r"period_s: expected a whole number of 0\.01 s steps, got 0\.015"):
        supervision.StallInjection.parse("0.1,0.015").period_steps(DT)
    code = cli.main(["run", str(write_system(tmp_path, fmus)), "--inject-stall", "0.1,0.015", "--quiet"])
    assert code == 2 and "whole number of 0.01 s steps" in capsys.readouterr().err
