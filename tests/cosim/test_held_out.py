"""The held-out check: the seeded paths, the command's arguments, the verdict, a tiny run end to end."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cosim.cli import main
from cosim.core.paths import REPO_ROOT
from cosim.tools.sweep.errors import SweepConfigError
from cosim.tools.sweep.held_out import parse_weights
from cosim.tools.sweep.held_out_paths import (KINDS, WORKSPACE, HeldOutPath, Workspace, held_out_paths,
                                              sampled_points, usable)
from cosim.tools.sweep.held_out_report import verdicts
from fmu_controller.mpc_build import POSTURE_TABLE_POINTS
from plant_models.paths.reach import posture_table


def _same(a: HeldOutPath, b: HeldOutPath) -> bool:
    points_equal = (a.points is None and b.points is None) or (
        a.points is not None and b.points is not None and np.array_equal(a.points, b.points))
    return a.name == b.name and dict(a.parameters) == dict(b.parameters) and points_equal


def test_the_held_out_paths_are_reproducible_by_seed():
    first, again, other = held_out_paths(4, 3), held_out_paths(4, 3), held_out_paths(4, 4)
    assert all(_same(a, b) for a, b in zip(first, again)) and len(first) == len(again) == 4
    assert not all(_same(a, b) for a, b in zip(first, other))


def test_every_held_out_path_is_reachable_and_inside_the_workspace(tmp_path):
    paths = held_out_paths(6, 0)
    assert [p.kind for p in paths] == [KINDS[i % len(KINDS)] for i in range(6)]
    for p in paths:
        tip = p.build(tmp_path)  # as the controller builds it: the CSV read back
        assert WORKSPACE.contains(sampled_points(tip, 4001)), p.name
        table = posture_table(tip, POSTURE_TABLE_POINTS)  # raises PathReachError if a point is out of reach
        assert table.shape == (POSTURE_TABLE_POINTS, 5)
        assert p.parameters["T"] >= 10.0


def test_a_draw_out_of_reach_or_outside_the_workspace_is_not_usable(tmp_path):
    good = held_out_paths(1, 0)[0]
    assert usable(good, tmp_path) is not None
    assert usable(good, tmp_path, Workspace(radius_m=0.001)) is None
    far = HeldOutPath(name="far", kind="ellipse",
                      parameters={**good.parameters, "ellipse_x": 0.0, "ellipse_y": 0.0, "ellipse_z": 0.030,
                                  "ellipse_a": 0.050, "ellipse_b": 0.050, "ellipse_tilt": 0.0})
    # every point 58 mm from the tool's base, which is 56 mm long: out of reach
    assert usable(far, tmp_path, Workspace(radius_m=1.0, z_low_m=0.0, z_high_m=1.0)) is None


@pytest.mark.parametrize("argv, names", [
    (["--paths", "-1"], ["--paths", "'-1'", "whole number"]),
    (["--paths", "two"], ["--paths", "'two'", "whole number"]),
    (["--seed", "1.5"], ["--seed", "'1.5'", "whole number"]),
    (["--workers", "0"], ["--workers", "'0'", "whole number >= 1"]),
    (["--stop-time", "0"], ["--stop-time", "'0'", "positive number of seconds"]),
    (["--weights", "w_q=1"], ["--weights", "'w_q=1'", "w_p"]),
    (["--weights", "t:w_p=abc"], ["--weights", "w_p", "'abc'", "finite number"]),
    (["--weights", "t:w_p=-1"], ["--weights", "w_p", "'-1'", ">= 0"]),
    (["--weights", "paper:w_t=1"], ["--weights", "'paper'", "label"]),
])
def test_bad_arguments_name_the_argument_the_value_and_the_expectation(capsys, argv, names):
    assert main(["held-out", *argv]) == 2
    err = capsys.readouterr().err
    for name in names:
        assert name in err, (name, err)


def test_a_given_set_keeps_the_papers_other_weights():
    w = parse_weights("t1:w_t=4.14,w_s=140")
    assert w.label == "t1"
    assert w.parameters["controller.w_t"] == 4.14 and w.parameters["controller.w_s"] == 140.0
    assert w.parameters["controller.w_p"] == 1e8  # the paper's


def test_a_preset_name_is_a_weight_set_and_a_wrong_one_is_named():
    from fmu_controller.weight_presets import preset

    w = parse_weights("tuned")
    assert w.label == "tuned"
    assert all(w.parameters[f"controller.{k}"] == v for k, v in preset("tuned").items())
    for text, what in (("nope", "expected one of"), ("paper", "always run")):
        with pytest.raises(SweepConfigError, match=f"--weights '{text}': .*{what}"):
            parse_weights(text)


def _row(path: str, weights: str, err: float, *, status: str = "completed", violations: int = 0) -> dict:
    return {"path": path, "weights": weights, "status": status, "err_x_max_mm": err, "err_y_max_mm": err / 2,
            "err_z_max_mm": err / 3, "violations": violations}


def test_the_verdict_needs_no_violation_no_larger_error_and_no_extra_stop():
    paper = [_row("a", "paper", 1.0), _row("b", "paper", 1.0)]
    v = verdicts(paper + [_row("a", "ok", 0.5), _row("b", "ok", 1.0)]
                 + [_row("a", "worse", 0.5), _row("b", "worse", 1.2)]
                 + [_row("a", "viol", 0.5, violations=2), _row("b", "viol", 0.5)]
                 + [_row("a", "stop", 0.5, status="supervised stop at t = 3.0 s"), _row("b", "stop", 0.5)])
    assert v["paper"]["meets_target"] is None
    assert v["ok"]["meets_target"] is True and v["ok"]["worst_error_ratio"] == 1.0
    assert v["worse"]["meets_target"] is False and "b: error 1.20x" in v["worse"]["reasons"][0]
    assert v["viol"]["meets_target"] is False and v["viol"]["violations"] == 2
    assert v["stop"]["meets_target"] is False and "supervised stop" in v["stop"]["reasons"][0]


def test_a_tiny_held_out_run_writes_every_file_with_its_rows(tmp_path, project_fmus):
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    proc = subprocess.run([sys.executable, "-m", "cosim", "held-out", "--paths", "1", "--stop-time", "0.3",
                           "--weights", "t:w_t=10", "--out", str(out), "--fmu-dir", str(project_fmus)],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode in (0, 1), proc.stdout + proc.stderr  # a verdict, not a configuration error
    for ext in ("csv", "md", "json", "png"):
        assert (out / f"held_out.{ext}").is_file()
    with (out / "held_out.csv").open() as f:
        rows = list(csv.DictReader(f))
    paths = ["ellipse_offcentre", "suture_zigzag", "held_out_00_ellipse"]
    assert [(r["path"], r["weights"]) for r in rows] == [(p, w) for w in ("paper", "t") for p in paths]
    for r in rows:  # every run, the zig-zag's CSV carried to the worker too, reached the stop time
        assert r["status"].startswith("stop time at xi") and float(r["t_end_s"]) == pytest.approx(0.3), r
        assert r["violations"] == "0" and float(r["err_x_max_mm"]) < 1.0
    doc = json.loads((out / "held_out.json").read_text())
    assert set(doc["verdict"]) == {"paper", "t"} and doc["verdict"]["paper"]["meets_target"] is None
    # "paper" means the paper's w_t even on a scenario whose file sets w_t = 10
    task = json.loads((out / "tasks" / rows[0]["task"] / "task.json").read_text())
    assert task["parameters"]["controller.w_t"] == 100.0
    assert "Verdict:" in (out / "held_out.md").read_text()
    assert (out / "systems" / "held_out_00_ellipse.toml").is_file()
