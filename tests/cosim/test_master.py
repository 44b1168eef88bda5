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

from cosim import master  # noqa: E402
from cosim.errors import ConfigError, FmiCallError, RunFailed  # noqa: E402
from cosim.master import run_system  # noqa: E402
from cosim.system import load_system  # noqa: E402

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
    assert master._LOG_ROUTES == {}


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
    assert cause.component == "integ" and cause.function == "fmi2DoStep" and cause.status == 4
    assert cause.time_s == 12 * DT
    assert any("injected failure at t=0.12" in m for m in cause.messages)
    assert err.value.result.steps == 12
    assert json.loads(err.value.result.run_json_path.read_text())["status"].startswith("failed: FmiCallError")
    assert os.listdir(private_tmp) == []
    assert master._LOG_ROUTES == {}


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
