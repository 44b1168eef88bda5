"""The tracking report on a synthetic trajectory.csv whose errors, violations and timing are known."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from cosim.core.errors import ConfigError
from cosim.paper.scenarios import start_posture_rad
from cosim.paper.summary import Summary
from cosim.core.interface import Variable
from cosim.paper.tracking_report import (ReportError, TrackingBounds, bounds_from_system, read_trajectory, summarize,
                                   write_tracking_report)
from cosim.core.system_records import ReportSpec
from cosim.paper.scenarios import system_path
from cosim.paper.tracking_report import report_for_run, run_name
from plant_models.kinematics import tip_position_np
from plot_check import horizontal_lines, legend_labels, legends_clear_of_data  # tests/: on sys.path
from plant_models.params import MOTOR_NAMES, THETA_MAX_RAD, TORQUE_NAMES

DT = 0.01
N_ROWS = 201  # t_0 and 200 steps
K_ACT = 150  # xi first reaches 1 at this row
BOUNDS = TrackingBounds(tau_max_mnm=0.5, theta_dot_max_rad_s=10.0, theta_ddot_max_rad_s2=10.0)


def _synthetic(rng: np.random.Generator, *, reach: bool = True) -> dict[str, np.ndarray]:
    """Columns of a closed loop with known errors, violations, T_act (see the asserts)."""
    k = np.arange(N_ROWS)
    cols: dict[str, np.ndarray] = {}
    xi = np.minimum(k / K_ACT, 1.0) if reach else np.minimum(k / K_ACT, 1.0) * 0.9
    cols["controller.xi"] = xi
    theta = np.array(start_posture_rad()) + 0.3 * np.sin(np.outer(k * DT, [1.0, 2.0, 3.0, 1.5, 2.5]))
    for j, m in enumerate(MOTOR_NAMES):
        cols[f"plant.theta_{m}"] = theta[:, j].copy()
        cols[f"plant.theta_dot_{m}"] = np.zeros(N_ROWS)
        cols[f"controller.theta_cmd_{m}"] = theta[:, j].copy()
        cols[f"controller.theta_dot_cmd_{m}"] = rng.uniform(-9.9, 9.9, N_ROWS)
        cols[f"controller.theta_ddot_cmd_{m}"] = rng.uniform(-9.9, 9.9, N_ROWS)
    # nominal error P(theta) - p_ref: known peaks inside the motion, a bigger one after it
    err = np.zeros((N_ROWS, 3))
    err[:, 2] = 0.3e-3
    err[40, 0] = 0.7e-3
    err[90, 1] = -1.2e-3
    err[180, :] = 9e-3  # after xi reached 1: not part of the motion
    p_ref = tip_position_np(theta) - err
    p_ref[0] = 0.0  # row 0 is no step: a garbage reference there must not count
    true_err = np.zeros((N_ROWS, 3))
    true_err[120] = [2.0e-3, -0.5e-3, 0.1e-3]
    tip = p_ref + true_err
    for j, a in enumerate("xyz"):
        cols[f"controller.p_ref_{a}"] = p_ref[:, j]
        cols[f"plant.tip_{a}"] = tip[:, j]
    # command violations: one position beyond its bound, one within the relative tolerance
    cols["controller.theta_cmd_e2"][120] = THETA_MAX_RAD[2] * (1 + 1e-6)
    cols["controller.theta_cmd_e2"][130] = -THETA_MAX_RAD[2] * (1 + 1e-10)
    cols["controller.theta_ddot_cmd_W"][10] = 10.5
    cols["controller.theta_ddot_cmd_j1"][11] = -12.0
    cols["controller.theta_ddot_cmd_R"][0] = 99.0  # row 0: not a step
    # measured torques: one beyond in the motion, one after it
    for j, m in enumerate(TORQUE_NAMES):
        cols[f"plant.tau_{m}"] = 0.4 * np.sin(k * 0.05 + j)
        cols[f"controller.tau_pred_{m}"] = 0.4 * np.sin(k * 0.05 + j)
    cols["plant.tau_j2"][50] = -0.62
    cols["controller.tau_pred_W"][70] = -0.47  # the planned torque's own maximum after the start transient
    cols["controller.tau_pred_R"][9] = 0.49  # t = 0.09 s: inside the start transient (0.1 s)
    cols["plant.tau_e1"][190] = 0.55
    # a velocity jump: finite-difference accelerations of +-20 rad/s2 at rows 30 and 31
    cols["plant.theta_dot_e1"][30] = 0.2
    s = np.full(N_ROWS, 0.8)
    s[1:K_ACT + 1] = np.linspace(0.7, 0.9, K_ACT)
    s[K_ACT + 1:] = 0.0  # after the motion: not in s_mean
    cols["controller.s"] = s
    lin = np.full(N_ROWS, 0.01)
    lin[77], lin[170] = 0.05, 0.9
    cols["controller.lin_err_max"] = lin
    solve = np.full(N_ROWS, 2.0)
    solve[100] = 9.0
    cols["controller.solve_time"] = solve
    cols["controller.fallback_count"] = np.where(k >= 60, 3, 0).astype(float)
    return cols


def _write_csv(path: Path, cols: dict[str, np.ndarray], *, truncate_last: bool = False) -> Path:
    names = list(cols)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time [s]"] + [f"{n} [1]" for n in names])
        for i in range(N_ROWS):
            w.writerow([repr(i * DT)] + [repr(float(cols[n][i])) for n in names])
    if truncate_last:
        text = path.read_text()
        path.write_text(text[: len(text) - 40])
    return path


@pytest.fixture()
def run_dir(tmp_path) -> Path:
    _write_csv(tmp_path / "trajectory.csv", _synthetic(np.random.default_rng(7)))
    return tmp_path


def test_summary_gives_the_known_numbers(run_dir, saved_figures):
    report = write_tracking_report(run_dir, bounds=BOUNDS, test=4, T_s=1.2)
    s = json.loads(report.summary_path.read_text())
    assert s == report.summary
    assert Summary.read(report.summary_path).to_json() == report.summary_path.read_text()  # what readers see
    assert s["test"] == 4 and s["T_s"] == 1.2 and s["title"] == "test 4" and s["xi_end"] == 1.0
    assert s["T_act_s"] == pytest.approx(K_ACT * DT, abs=1e-12)
    assert s["err_max_mm"] == pytest.approx([0.7, 1.2, 0.3], abs=1e-9)
    assert s["err_true_max_mm"] == pytest.approx([2.0, 0.5, 0.1], abs=1e-9)
    assert s["tau_abs_max_mNm"] == pytest.approx(0.62, abs=1e-12)
    assert s["tau_model_abs_max_mNm"] == pytest.approx(0.49, abs=1e-12)
    assert s["tau_model_settled_max_mNm"] == pytest.approx(0.47, abs=1e-12)
    assert s["s_mean"] == pytest.approx(0.8, abs=1e-12)  # the linspace 0.7..0.9 over the motion only
    assert s["lin_err_max_mNm"] == pytest.approx(0.05)
    assert s["violations"] == {"theta": 1, "theta_dot": 0, "theta_ddot": 2, "tau": 2,
                               "tau_excess_max_mNm": pytest.approx(0.12, abs=1e-12)}
    assert s["violations_measured"] == {"theta": 0, "theta_dot": 0, "theta_ddot": 2}
    assert s["solve_ms"] == {"median": 2.0, "p99": 2.0, "max": 9.0}
    assert s["fallback_steps"] == 3
    assert s["steps"] == N_ROWS - 1 and s["motion_steps"] == K_ACT
    assert s["status"] == "completed" and s["run_status"] == "completed"
    assert s["bounds"]["tau_max_mnm"] == 0.5 and s["bounds"]["theta_max_rad"] == list(THETA_MAX_RAD)
    assert sorted(p.name for p in report.plots) == ["errors.png", "motors.png", "path.png", "tip_xy.png",
                                                    "torques.png"]
    for name, axes in {"motors.png": 15, "torques.png": 6, "errors.png": 3, "path.png": 2, "tip_xy.png": 2}.items():
        saved_figures.check(run_dir / name, axes=axes)  # motors: 3 rows x 5 motors; torques: 6 motors


def test_plots_keep_plan_and_measurement_apart_and_legends_off_the_data(run_dir, saved_figures):
    write_tracking_report(run_dir, bounds=BOUNDS, title="my path", s_ref=0.85)
    motors = saved_figures.figure(run_dir / "motors.png")
    for ax in motors.axes[:10]:  # theta and theta_dot rows: plan and measurement in each
        lines = {line.get_label(): line for line in ax.get_lines()}
        planned, measured = lines["planned"], lines["measured"]
        assert planned.get_linestyle() == "--" and measured.get_linestyle() == "-"
        assert planned.get_color() != measured.get_color()
        assert planned.get_zorder() >= measured.get_zorder() and ax.get_lines().index(planned) > \
            ax.get_lines().index(measured)  # the dashed plan is drawn over the measurement
    for name in ("motors.png", "torques.png", "errors.png", "path.png", "tip_xy.png"):
        fig = saved_figures.figure(run_dir / name)
        assert legends_clear_of_data(fig), f"{name} has no legend"
        assert "my path" in fig.get_suptitle()
    assert {"measured", "planned (linearized model)", "bound"} <= legend_labels(
        saved_figures.figure(run_dir / "torques.png"))
    s_axes, xi_axes = saved_figures.figure(run_dir / "path.png").axes
    assert 0.85 in horizontal_lines(s_axes) and 1.0 in horizontal_lines(xi_axes)


def _lines(ax) -> dict:
    return {line.get_label(): line for line in ax.get_lines()}


def test_tip_xy_draws_the_desired_path_the_measured_and_the_true_tip(run_dir, saved_figures):
    write_tracking_report(run_dir, bounds=BOUNDS, title="circle")
    cols = _synthetic(np.random.default_rng(7))  # what the fixture wrote to trajectory.csv
    theta = np.stack([cols[f"plant.theta_{m}"] for m in MOTOR_NAMES], axis=1)[1:]
    p_ref = np.stack([cols[f"controller.p_ref_{a}"] for a in "xyz"], axis=1)[1:]
    tip = np.stack([cols[f"plant.tip_{a}"] for a in "xyz"], axis=1)[1:]
    saved_figures.check(run_dir / "tip_xy.png", axes=2)
    fig = saved_figures.figure(run_dir / "tip_xy.png")
    assert "circle" in fig.get_suptitle() and legends_clear_of_data(fig)
    assert {"P_d", "measured tip P(theta)", "true tip (plant)"} <= legend_labels(fig)
    xy, z = fig.axes
    assert xy.get_xlabel() == "x [mm]" and xy.get_ylabel() == "y [mm]" and xy.get_aspect() == 1.0
    lines = _lines(xy)
    for label, want in (("P_d", p_ref), ("measured tip P(theta)", tip_position_np(theta)), ("true tip (plant)", tip)):
        np.testing.assert_allclose(lines[label].get_xdata(), want[:, 0] * 1e3, rtol=1e-12, atol=0)
        np.testing.assert_allclose(lines[label].get_ydata(), want[:, 1] * 1e3, rtol=1e-12, atol=0)
    np.testing.assert_allclose(lines["start"].get_xydata(), p_ref[:1, :2] * 1e3)
    assert xy.get_lines().index(lines["P_d"]) > xy.get_lines().index(lines["measured tip P(theta)"])  # drawn over
    # the z strip: the known errors of the synthetic run (P(theta) 0.3 mm above P_d, 9 mm at row 180;
    # the true tip 0.1 mm above at row 120), over time, and P_d's own line at 0
    strip = _lines(z)
    t = np.arange(1, N_ROWS) * DT
    want_meas = np.full(N_ROWS - 1, 0.3)
    want_meas[179] = 9.0
    want_true = np.zeros(N_ROWS - 1)
    want_true[119] = 0.1
    for label, want in (("measured tip P(theta)", want_meas), ("true tip (plant)", want_true)):
        np.testing.assert_allclose(strip[label].get_xdata(), t, atol=1e-12)
        np.testing.assert_allclose(strip[label].get_ydata(), want, atol=1e-9)
    assert 0.0 in horizontal_lines(z) and z.get_xlabel() == "t [s]" and "mm" in z.get_ylabel()


def test_tip_xy_without_the_true_tip_or_the_reference(tmp_path, saved_figures):
    cols = _synthetic(np.random.default_rng(5))
    for a in "xyz":
        del cols[f"plant.tip_{a}"]
    _write_csv(tmp_path / "trajectory.csv", cols)
    write_tracking_report(tmp_path, bounds=BOUNDS)
    fig = saved_figures.figure(tmp_path / "tip_xy.png")
    assert "true tip (plant)" not in legend_labels(fig) and "P_d" in _lines(fig.axes[0])
    for a in "xyz":
        del cols[f"controller.p_ref_{a}"]
    _write_csv(tmp_path / "trajectory.csv", cols)
    (tmp_path / "tip_xy.png").unlink()
    report = write_tracking_report(tmp_path, bounds=BOUNDS)
    assert "tip_xy.png" not in {p.name for p in report.plots} and not (tmp_path / "tip_xy.png").exists()


def test_only_the_papers_own_file_is_named_after_its_test(tmp_path):
    spec = ReportSpec(kind="tracking", test=1)
    paper = SimpleNamespace(path=system_path(1), report=spec)
    assert run_name(paper) == (1, "test 1")
    copy = SimpleNamespace(path=tmp_path / "mycircle.toml", report=spec)  # a copy of test1.toml elsewhere
    assert run_name(copy) == (None, "mycircle")
    titled = SimpleNamespace(path=tmp_path / "mycircle.toml", report=ReportSpec(kind="tracking", test=1,
                                                                                  title="slow circle"))
    assert run_name(titled) == (None, "slow circle")
    assert run_name(SimpleNamespace(path=system_path(2), report=spec)) == (None, "test2")  # test = 1 in test2.toml


def test_the_report_of_a_copy_names_the_copy(run_dir, saved_figures):
    system = _fake_system({"tau_max": 0.5, "theta_dot_max": 10.0, "theta_ddot_max": 10.0, "s_ref": 0.9}, {})
    system.path, system.report = run_dir / "mycircle.toml", ReportSpec(kind="tracking", test=1)
    report = report_for_run(system, run_dir, "completed")
    assert report.summary["test"] is None and report.summary["title"] == "mycircle"
    assert report.line.startswith("tracking report (completed) of mycircle: T_act = 1.50 s, ")
    assert saved_figures.figure(run_dir / "motors.png").get_suptitle().endswith("mycircle")
    assert "test 1" not in report.line


def test_a_measured_state_is_judged_against_the_reference_it_answers(tmp_path):
    # A robot that answers two steps late: the reference each measured row answers (the controller's
    # p_ref_meas, logged by the step that read it: the next row) lies two rows behind that row's own
    # p_ref. Against it the error is the robot's; the row pairing adds the delay.
    cols = _synthetic(np.random.default_rng(3))
    answered = np.stack([cols[f"controller.p_ref_{a}"] for a in "xyz"], axis=1)  # tip - the known errors
    ahead = np.vstack([answered[2:], answered[-1:], answered[-1:]])  # the step's own target: two rows on
    for j, a in enumerate("xyz"):
        cols[f"controller.p_ref_{a}"] = ahead[:, j]
        cols[f"controller.p_ref_meas_{a}"] = np.concatenate([[0.0], answered[:-1, j]])
    s = summarize(read_trajectory(_write_csv(tmp_path / "trajectory.csv", cols)), bounds=BOUNDS)
    assert s["err_max_mm"] == pytest.approx([0.7, 1.2, 0.3], abs=1e-9)  # the robot's own errors
    # the row pairing charges the two-step lag to the tracking
    assert max(abs(r - e) for r, e in zip(s["err_row_max_mm"], [0.7, 1.2, 0.3])) > 1e-2
    # lock-step (p_ref_meas of the next row = this row's p_ref): the two pairings agree
    cols = _synthetic(np.random.default_rng(3))
    for a in "xyz":
        cols[f"controller.p_ref_meas_{a}"] = np.concatenate([[0.0], cols[f"controller.p_ref_{a}"][:-1]])
    s = summarize(read_trajectory(_write_csv(tmp_path / "trajectory.csv", cols)), bounds=BOUNDS)
    assert s["err_max_mm"] == s["err_row_max_mm"] == pytest.approx([0.7, 1.2, 0.3], abs=1e-9)


def test_motion_that_never_ends_is_incomplete_and_covers_every_step(tmp_path):
    cols = _synthetic(np.random.default_rng(1), reach=False)
    traj = read_trajectory(_write_csv(tmp_path / "trajectory.csv", cols))
    s = summarize(traj, bounds=BOUNDS, test=1, T_s=30.0)
    assert s["T_act_s"] is None and s["status"] == "incomplete"
    assert s["err_max_mm"] == pytest.approx([9.0, 9.0, 9.0])  # the row-180 error is now in the window
    assert s["lin_err_max_mNm"] == pytest.approx(0.9)
    assert s["motion_steps"] == N_ROWS - 1


def test_failed_run_and_truncated_last_row_are_reported_as_incomplete(tmp_path):
    _write_csv(tmp_path / "trajectory.csv", _synthetic(np.random.default_rng(2)), truncate_last=True)
    report = write_tracking_report(tmp_path, bounds=BOUNDS, run_status="failed: FmiCallError: x", plots=False)
    assert report.summary["steps"] == N_ROWS - 2  # the half-written last row dropped
    assert report.summary["status"] == "incomplete" and report.summary["T_act_s"] == pytest.approx(1.5)
    assert report.plots == ()


def test_a_last_row_cut_inside_its_last_number_is_dropped_not_read_short(tmp_path):
    """A kill can cut the row being written anywhere, also inside its last number, which then
    still parses: only the missing line end tells, and every report must drop that row."""
    from cosim.paper.trajectory import read_trajectory

    path = _write_csv(tmp_path / "trajectory.csv", _synthetic(np.random.default_rng(4)))
    text = path.read_text()
    path.write_text(text[:-3])  # the newline and the last two digits of the last cell
    traj = read_trajectory(path)
    assert traj.n_rows == N_ROWS - 1 and traj.time_s[-1] == pytest.approx((N_ROWS - 2) * DT)
    path.write_text(text)
    assert read_trajectory(path).n_rows == N_ROWS


def test_a_last_row_cut_inside_a_quoted_text_after_its_line_break_is_dropped(tmp_path):
    """A text cell may hold a line break; a row cut right after it ends the file in a newline,
    but inside the quotes."""
    from cosim.paper.trajectory import read_trajectory

    head = "time [s],c.x [1],c.reason [1]\n"
    rows = ['0.0,1.0,""\n', '0.01,2.0,"stop, because\nthe link"\n']
    path = tmp_path / "trajectory.csv"
    path.write_text(head + "".join(rows))
    whole = read_trajectory(path)
    assert whole.n_rows == 2 and whole.text["c.reason"][1] == "stop, because\nthe link"
    path.write_text(head + rows[0] + '0.01,2.0,"stop, because\n')
    cut = read_trajectory(path)
    assert cut.n_rows == 1 and cut.columns["c.x"].tolist() == [1.0]
    path.write_text(head)  # header only: no rows, nothing dropped
    assert read_trajectory(path).n_rows == 0


def test_a_nan_command_counts_as_a_violation_and_json_stays_valid(tmp_path):
    cols = _synthetic(np.random.default_rng(3))
    cols["controller.theta_dot_cmd_R"][5] = np.nan
    cols["controller.solve_time"][:] = np.nan
    _write_csv(tmp_path / "trajectory.csv", cols)
    report = write_tracking_report(tmp_path, bounds=BOUNDS, plots=False)
    assert report.summary["violations"]["theta_dot"] == 1
    assert report.summary["solve_ms"] == {"median": None, "p99": None, "max": None}
    json.loads(report.summary_path.read_text())


def test_missing_xi_or_file_is_a_report_error(tmp_path):
    with pytest.raises(ReportError, match="does not exist"):
        read_trajectory(tmp_path / "nope.csv")
    cols = _synthetic(np.random.default_rng(4))
    del cols["controller.xi"]
    with pytest.raises(ReportError, match="controller.xi"):
        summarize(read_trajectory(_write_csv(tmp_path / "t.csv", cols)), bounds=BOUNDS)


def _fake_system(params: dict, starts: dict) -> SimpleNamespace:
    variables = {name: Variable(name=name, causality="parameter", type="Real", unit=None, value_reference=i,
                                start=str(v)) for i, (name, v) in enumerate(starts.items())}
    comp = SimpleNamespace(name="controller", parameters=params, interface=SimpleNamespace(variables=variables))

    def component(name: str):
        if name != "controller":
            raise KeyError(name)
        return comp
    return SimpleNamespace(path=Path("sys.toml"), component=component)


def test_bounds_come_from_the_system_then_the_fmu_defaults():
    system = _fake_system({"tau_max": 0.5, "theta_dot_max": 100.0},
                          {"tau_max": 1.0, "theta_ddot_max": 10.0, "theta_max_e1": 50.0})
    b = bounds_from_system(system)
    assert (b.tau_max_mnm, b.theta_dot_max_rad_s, b.theta_ddot_max_rad_s2) == (0.5, 100.0, 10.0)
    assert b.theta_max_rad == (280.0, 50.0, 47.0, 74.0, 74.0)
    with pytest.raises(ReportError, match="theta_ddot_max"):
        bounds_from_system(_fake_system({"tau_max": 0.5, "theta_dot_max": 1.0}, {}))


@pytest.mark.parametrize("kwargs,name", [
    ({"tau_max_mnm": 0.0}, "tau_max_mnm"),
    ({"theta_dot_max_rad_s": float("inf")}, "theta_dot_max_rad_s"),
    ({"theta_max_rad": (1.0, 2.0)}, "theta_max_rad"),
])
def test_bounds_are_validated(kwargs, name):
    base = {"tau_max_mnm": 1.0, "theta_dot_max_rad_s": 10.0, "theta_ddot_max_rad_s2": 10.0}
    with pytest.raises(ConfigError, match=name):
        TrackingBounds(**{**base, **kwargs})


def test_measured_acceleration_is_taken_over_the_robots_own_sample_times():
    """A HIL robot's samples arrive 1, 2 or 0 steps apart (the clocks' phase, a lost state): at a
    constant 60 rad/s2 the difference per master step read 120 where two ticks came at once; over
    the adapter's sample_time it is 60 everywhere; a held row gives no difference, and a new
    session (its time starts again) none across it."""
    from cosim.paper.tracking_report import _measured_acceleration

    dt = 0.01
    ticks = np.array([0, 1, 3, 4, 4, 5, 7, 8, 0, 1, 2], dtype=float)  # held at row 4, a new session at row 8
    v = 60.0 * (ticks + np.where(np.arange(ticks.size) >= 8, 100.0, 0.0)) * dt
    theta_dot = np.repeat(v[:, None], 5, axis=1)
    per_step = _measured_acceleration(theta_dot[:8], None, dt)
    assert per_step.max() == pytest.approx(120.0)  # the artefact the robot's times remove
    robot = _measured_acceleration(theta_dot, ticks * dt, dt)
    np.testing.assert_allclose(robot, 60.0)
    assert robot.shape == (7, 5)  # 9 rows carry a new sample (not the held one, nor the reset one); none across
