"""Table II assembly from summaries: rows, files, a failed test that does not sink the others."""

from __future__ import annotations

import csv
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cosim.core.errors import ConfigError
from cosim.paper.scenarios import paper_test
from cosim.paper.summary import Summary
from cosim.paper.scenarios import CONTROLLER_FMU, PLANT_FMU
from cosim.paper.table2 import (TABLE2_COLUMNS, parse_tests, row_from_summary, run_table2, table2_console,
                                table2_markdown, write_table2)
from cosim.paper.table2_render import CONSOLE_WIDTH
from cosim.paper.time_optimal_free import FreeTimeOptimalError, paper_test_min_time_free
from plot_check import check_png, horizontal_lines, legend_labels, legends_clear_of_data  # tests/: on sys.path
from summary_factory import make_summary


def _summary(test: int, *, err=(0.4, 0.9, 1.1), status: str = "completed") -> Summary:
    p = paper_test(test)
    return make_summary(test=test, T_s=p.T_s, s_ref=p.s_ref, T_act_s=p.T_s * 1.1, err_max_mm=err,
                        err_true_max_mm=(1.0, 1.0, 1.0), tau_abs_max_mNm=0.52, s_mean=0.91, lin_err_max_mNm=0.03,
                        violations=dict(tau=4, tau_excess_max_mNm=0.02), status=status,
                        bounds=dict(tau_max_mnm=p.tau_bound_mNm, theta_dot_max_rad_s=p.vel_bound_rad_s,
                                    theta_ddot_max_rad_s2=p.acc_bound_rad_s2, theta_max_rad=(280, 55, 47, 74, 74)))


def test_row_takes_results_from_the_summary():
    row = row_from_summary(4, _summary(4))
    assert list(row) == list(TABLE2_COLUMNS)
    assert (row["err_x_max_mm"], row["err_y_max_mm"], row["err_z_max_mm"]) == (0.4, 0.9, 1.1)
    assert row["T_act_s"] == pytest.approx(33.0) and row["s_mean"] == 0.91 and row["lin_err_max_mNm"] == 0.03
    assert (row["tau_bound_mNm"], row["vel_bound_rad_s"], row["s_ref"]) == (0.5, 10.0, 1.0)
    assert (row["viol_theta"], row["viol_theta_dot"], row["viol_theta_ddot"]) == (0, 0, 0)
    assert row["tau_excess_max_mNm"] == 0.02 and row["status"] == "completed"
    # the least time over the redundancy is below the one along the posture table
    assert 0.0 < row["T_min_free_s"] == paper_test_min_time_free(10.0, 10.0) < row["T_min_s"]


def test_a_free_min_time_that_does_not_converge_leaves_its_cell_empty(monkeypatch, caplog):
    def not_converged(v: float, a: float) -> float:
        raise FreeTimeOptimalError("IPOPT: expected a converged solve on 160 intervals, got status 'x'")

    from cosim.paper import table2

    monkeypatch.setattr("cosim.paper.table2.paper_test_min_time_free", not_converged)
    table2._min_time_free.cache_clear()  # an earlier test's answer is cached
    try:
        row = row_from_summary(4, _summary(4))
        row_from_summary(5, _summary(5))  # the same bounds: the failure is not solved again
    finally:
        table2._min_time_free.cache_clear()
    assert row["T_min_free_s"] is None and row["T_min_s"] > 0.0 and row["status"] == "completed"
    assert "T_min_free at 10 rad/s" in caplog.text and "status 'x'" in caplog.text
    assert caplog.text.count("T_min_free at 10 rad/s") == 1


def test_failed_test_is_marked_with_the_papers_setup_and_no_results():
    row = row_from_summary(6, None, error="exit 1: boom")
    assert row["status"] == "failed: exit 1: boom"
    assert (row["T_s"], row["tau_bound_mNm"], row["s_ref"]) == (15.0, 0.5, 0.85)
    assert all(row[k] is None for k in ("T_act_s", "err_x_max_mm", "s_mean", "viol_theta", "tau_abs_max_mNm"))
    partial = row_from_summary(2, _summary(2, status="incomplete"), error="exit 1: FMU died")
    assert partial["status"] == "incomplete: exit 1: FMU died" and partial["s_mean"] == 0.91


def test_files_hold_every_row_and_the_papers_values(tmp_path, saved_figures):
    rows = [row_from_summary(t, _summary(t)) for t in (1, 2)] + [row_from_summary(3, None, error="x")]
    result = write_table2(rows, tmp_path)
    with result.csv_path.open(newline="") as f:
        table = list(csv.reader(f))
    assert tuple(table[0]) == TABLE2_COLUMNS and len(table) == 4
    assert table[3][TABLE2_COLUMNS.index("status")] == "failed: x"
    assert table[3][TABLE2_COLUMNS.index("err_x_max_mm")] == ""
    assert float(table[1][TABLE2_COLUMNS.index("err_z_max_mm")]) == 1.1
    md = result.md_path.read_text()
    assert "| 0.4 / 0.5 |" in md and "| 0.4 / 0.6 |" in md  # ours / paper, test 1 and test 2 err_x
    assert "| 35.1 / 32.1 |" not in md and "| 33 / 32.1 |" in md  # T_act ours (1.1 T) / paper
    assert "– / 2.3" in md  # the failed test 3: our err_z missing, the paper's shown
    saved_figures.check(result.png_path, axes=4)
    fig = saved_figures.figure(result.png_path)
    assert 1.0 in horizontal_lines(fig.axes[3])  # |τ|max / τ_M against its bound
    assert {"this implementation", "paper"} <= legend_labels(fig) and legends_clear_of_data(fig)
    assert all(ax.get_legend() is None for ax in fig.axes)  # one legend, for every panel
    assert not result.all_completed


def test_a_table_without_any_result_has_no_plot(tmp_path):
    (tmp_path / "table2.png").write_bytes(b"from an earlier run")
    result = write_table2([row_from_summary(t, None, error="exit 2: x") for t in (1, 2)], tmp_path)
    assert result.png_path is None and not (tmp_path / "table2.png").exists()
    assert result.csv_path.is_file() and "no table2.png" in result.files_line()


def test_console_table_fits_100_columns_and_says_why_a_test_failed():
    reason = "exit 2: configuration error: systems/test3.toml: 2 problems: " + "x" * 150 + " the end"
    # three significant digits everywhere, as a real run gives them (0.552, 0.617, 48.6)
    summaries = {t: dataclasses.replace(_summary(t, err=(0.123456, 12.3456, 1.5)), T_act_s=48.61, s_mean=0.6172,
                                        tau_abs_max_mNm=0.5518) for t in range(1, 8)}
    rows = [row_from_summary(t, summaries[t]) for t in range(1, 8) if t != 3]
    rows.insert(2, row_from_summary(3, None, error=reason))
    text = table2_console(rows, details="results/table2.md")
    lines = text.splitlines()
    assert max(len(line) for line in lines) <= CONSOLE_WIDTH
    assert len(max(table2_markdown(rows).splitlines(), key=len)) > CONSOLE_WIDTH  # the file keeps every column
    body = [line for line in lines[1:8]]
    assert [line.split()[0] for line in body] == [str(t) for t in range(1, 8)]
    assert [line.split()[-1] for line in body] == ["completed"] * 2 + ["failed"] + ["completed"] * 4
    assert "0.12/12.35/1.50" in body[0] and "0.5/0.8/1.6" in body[0]  # ours, then the paper's, per axis
    assert "48.6 / 32.1" in body[0] and "0.552 / 0.949" in body[0] and "0.617 / 0.934" in body[0]
    assert "the end" in text and "results/table2.md" in text  # the whole reason, wrapped below


def test_markdown_has_one_line_per_row():
    md = table2_markdown([row_from_summary(t, _summary(t)) for t in range(1, 8)])
    assert sum(1 for line in md.splitlines() if line.startswith("| ") and line[2].isdigit()) == 7


_FAKE_CHILD = """
import json, sys
from pathlib import Path
system, out = Path(sys.argv[1]), Path(sys.argv[2])
test = int(system.stem.removeprefix("test"))
if test == 3:
    print("simulated crash of test 3")
    sys.exit(1)
out.joinpath("summary.json").write_text(json.dumps(json.loads(sys.argv[3])[str(test)]))
"""


def _placeholder_fmus(directory: Path) -> Path:
    """Files under the FMUs' names: the children below are fakes that never open them."""
    directory.mkdir()
    for name in (CONTROLLER_FMU, PLANT_FMU):
        (directory / name).write_bytes(b"")
    return directory


def test_run_table2_in_parallel_children_survives_a_failed_test(tmp_path):
    summaries = json.dumps({str(t): _summary(t).to_dict() for t in (1, 5, 7)})
    stale = tmp_path / "test3"
    stale.mkdir()
    _summary(3).write(stale / "summary.json")  # from an earlier run: must not count

    def command(system: Path, out_dir: Path, fmu_dir: Path) -> list[str]:
        return [sys.executable, "-c", _FAKE_CHILD, str(system), str(out_dir), summaries]

    done = []
    result = run_table2(tmp_path, tests=[1, 3, 5, 7], jobs=2, command=command, on_done=done.append,
                        fmu_dir=_placeholder_fmus(tmp_path / "fmus"))
    assert sorted(o.test for o in done) == [1, 3, 5, 7]
    status = {r["test"]: r["status"] for r in result.rows}
    assert status[1] == status[5] == status[7] == "completed"
    assert status[3].startswith("failed: exit 1: simulated crash of test 3")
    assert [r["test"] for r in result.rows] == [1, 3, 5, 7]
    assert result.rows[2]["s_ref"] == 0.85
    assert (tmp_path / "test3" / "console.log").read_text().strip() == "simulated crash of test 3"


def test_missing_fmus_stop_table2_before_any_test(tmp_path):
    started = []

    def command(system: Path, out_dir: Path, fmu_dir: Path) -> list[str]:
        started.append(system)
        return [sys.executable, "-c", "pass"]

    with pytest.raises(ConfigError) as err:
        run_table2(tmp_path / "out", tests=[1, 2], command=command, fmu_dir=tmp_path / "no-fmus")
    msg = str(err.value)
    assert "python -m cosim build" in msg and CONTROLLER_FMU in msg and PLANT_FMU in msg
    assert str(tmp_path / "no-fmus") in msg
    assert started == [] and not (tmp_path / "out").exists()  # no test run, no table, no plot


_CONFIG_ERROR_CHILD = """
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
out.joinpath("run.json").write_text(json.dumps({"status": "failed: x.toml: 2 problems:\\n  first one\\n  second one"}))
print("configuration error: x.toml: 2 problems:\\n  first one\\n  second one", file=sys.stderr)
sys.exit(2)
"""


def test_a_failed_childs_reason_keeps_every_problem_it_lists(tmp_path):
    def command(system: Path, out_dir: Path, fmu_dir: Path) -> list[str]:
        return [sys.executable, "-c", _CONFIG_ERROR_CHILD, str(out_dir)]

    result = run_table2(tmp_path, tests=[4], command=command, fmu_dir=_placeholder_fmus(tmp_path / "fmus"))
    assert result.rows[0]["status"] == "failed: exit 2: failed: x.toml: 2 problems: first one second one"
    assert result.png_path is None


def test_bad_test_selection_is_a_config_error(tmp_path):
    assert parse_tests("1, 2,7") == [1, 2, 7]
    for text in ("1,x", ""):
        with pytest.raises(ConfigError, match="--tests"):
            parse_tests(text)
    with pytest.raises(ConfigError, match="tests: expected some of"):
        run_table2(tmp_path, tests=[9])


@pytest.fixture(scope="module")
def built_fmus(tmp_path_factory) -> Path:
    """The FMUs as ``python -m cosim build`` writes them, once for this module's closed-loop runs."""
    out = tmp_path_factory.mktemp("fmus")
    built = subprocess.run([sys.executable, "-m", "cosim", "build", "--out", str(out)], cwd=REPO, capture_output=True,
                           text=True, timeout=600)
    assert built.returncode == 0, built.stdout + built.stderr
    return out


REPO = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_short_closed_loop_smoke_run_writes_a_report(tmp_path, built_fmus):
    repo = REPO
    cli = [sys.executable, "-m", "cosim"]
    from fmu_controller.torque_model import TorqueModel

    # A seeded random network stands in for the trained one: this checks the plumbing, not tracking.
    model = TorqueModel.random(3, tau_max_mnm=0.3).save(tmp_path / "model.npz")
    done = subprocess.run(cli + ["run", "systems/test7.toml", "--out", str(tmp_path / "run"), "--stop-time", "0.5",
                                 "--fmu-dir", str(built_fmus), "--set", f'controller.model_file="{model}"',
                                 "--quiet"],
                          cwd=repo, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["steps"] == 50 and s["status"] == "incomplete" and s["T_act_s"] is None  # 0.5 s of a 15 s path
    assert s["violations"]["theta"] == s["violations"]["theta_dot"] == s["violations"]["theta_ddot"] == 0
    assert max(s["err_max_mm"]) < 5.0 and 0.0 <= s["s_mean"] <= 1.0 and s["solve_ms"]["median"] > 0
    check_png(tmp_path / "run" / "motors.png", width_px=16 * 90, height_px=8 * 90)  # cosim.paper.tracking_report


@pytest.mark.slow
def test_each_tests_output_has_its_tip_path(tmp_path, built_fmus, saved_figures):
    """A real Table II child (``cosim run``, 1 s of test 7) writes tip_xy.png beside its trajectory,
    and the picture is the one drawn here from that trajectory: P_d and P(theta) of its rows."""
    import shutil

    from matplotlib.image import imread

    from cosim.paper.table2 import cli_command
    from cosim.paper.tracking_report import read_trajectory, write_tracking_report
    from plant_models.kinematics import tip_position_np
    from plant_models.params import MOTOR_NAMES

    def command(system: Path, out_dir: Path, fmu_dir: Path) -> list[str]:
        return cli_command(system, out_dir, fmu_dir) + ["--stop-time", "1.0"]

    result = run_table2(tmp_path / "t2", tests=[7], command=command, fmu_dir=built_fmus, timeout_s=600)
    test_dir = tmp_path / "t2" / "test7"
    assert result.rows[0]["status"] == "incomplete", result.rows[0]["status"]  # 1 s of a 15 s path
    child_png = check_png(test_dir / "tip_xy.png", width_px=8 * 90, height_px=10 * 90)
    again = tmp_path / "again"
    again.mkdir()
    shutil.copy(test_dir / "trajectory.csv", again)
    write_tracking_report(again, bounds=Summary.read(test_dir / "summary.json").bounds, test=7)
    assert np.array_equal(imread(again / "tip_xy.png"), child_png)  # the child drew this very figure
    saved_figures.check(again / "tip_xy.png", axes=2)
    traj = read_trajectory(test_dir / "trajectory.csv")
    p_ref = traj.stack([f"controller.p_ref_{a}" for a in "xyz"])[1:] * 1e3
    measured = tip_position_np(traj.stack([f"plant.theta_{m}" for m in MOTOR_NAMES])[1:]) * 1e3
    xy = saved_figures.figure(again / "tip_xy.png").axes[0]
    lines = {line.get_label(): line for line in xy.get_lines()}
    np.testing.assert_allclose(lines["P_d"].get_xydata(), p_ref[:, :2], rtol=1e-12)
    np.testing.assert_allclose(lines["measured tip P(theta)"].get_xydata(), measured[:, :2], rtol=1e-12)
    assert len(p_ref) == 100 and np.ptp(p_ref[:, 1]) > 0.1  # 100 steps along the circle, not one point
