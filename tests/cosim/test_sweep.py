"""Sweeps on Dask: the sweep file, the parameter sets, the task runner, resuming, tuning.

The end-to-end tests run short (0.2 s) co-simulations of test 2, each in its own
``python -m cosim run`` child, on a 2-worker LocalCluster reached through its scheduler address
(the ``--scheduler`` path); the CLI test lets the sweep start its own cluster.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cosim.core.paths import REPO_ROOT
from cosim.tools.sweep import (PAPER_WEIGHTS, RESULTS_CSV, RESULTS_PNG, ParamRange, SweepConfigError, TaskResult,
                               TuneSpec, load_sweep, make_tasks, propose, run_sweep, score, task_key)
from summary_factory import make_summary  # tests/: on sys.path through its conftest

SYSTEM = (REPO_ROOT / "systems" / "test2.toml").as_posix()


def _write(tmp_path: Path, text: str, name: str = "sweep.toml") -> Path:
    path = tmp_path / name
    path.write_text(f'system = "{SYSTEM}"\n' + text)
    return path


def _task_module_file() -> str:
    """The file a worker takes the task function from: the module its pickle names."""
    from cosim.tools.sweep import run_task

    return sys.modules[run_task.__module__].__file__


@pytest.fixture(scope="module")
def scheduler():
    """A LocalCluster whose workers run this tree's cosim. Spawned workers start with this
    process's sys.path, where FMUs loaded in-process by earlier tests put their resources (the
    HIL adapter's holds a partial ``cosim``), ahead of the tree; the installed package is then
    found instead of the code under test."""
    from distributed import Client, LocalCluster

    saved = list(sys.path)
    sys.path.insert(0, str(REPO_ROOT))
    try:
        cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                               silence_logs=40)
    finally:
        sys.path[:] = saved
    with cluster, Client(cluster.scheduler_address) as client:
        files = set(client.run(_task_module_file).values())
        assert files == {str(REPO_ROOT / "cosim" / "tools" / "sweep" / "tasks.py")}, files
        yield cluster.scheduler_address


# --- the file ------------------------------------------------------------------------------------

@pytest.mark.parametrize("text, match", [
    ("colour = 1\n[grid]\n'controller.w_t' = [1.0]\n", r"sweep.toml: unknown key 'colour'"),
    ("[random]\ncount = 2\nseed = 0\nsede = 1\n'controller.w_t' = { low = 1.0, high = 2.0 }\n",
     r"unknown key 'random.sede'"),
    ("[grid]\n'controller.w_tt' = [1.0]\n", r"has no variable 'w_tt'.*did you mean 'w_t'"),
    ("[grid]\n'controller.N' = [10, 2.5]\n", r"grid.controller.N: expected an integer"),
    ("[grid]\n'plant.friction_scale' = []\n", r"grid.plant.friction_scale: expected a non-empty list"),
    ("[tune]\nrounds = 1\nbatch = 1\nseed = 0\ntau_excess_cap_mnm = 0.1\n"
     "'controller.w_t' = { low = 0.0, high = 2.0, log = true }\n", r"tune.controller.w_t: low: expected > 0"),
    ("[random]\ncount = 2\nseed = 0\n'controller.w_t' = { low = 3.0, high = 2.0 }\n", r"expected low < high"),
    ("[grid]\n'controller.w_t' = [1.0]\n[random]\ncount = 1\nseed = 0\n'controller.w_a' = { low = 1.0, high = 2.0 }\n",
     r"expected exactly one of \[grid\], \[random\], \[tune\]"),
])
def test_bad_sweep_files_name_the_file_and_key(tmp_path, project_fmus, text, match):
    with pytest.raises(SweepConfigError, match=match):
        load_sweep(_write(tmp_path, text), fmu_dir=project_fmus)


def test_grid_is_the_product_and_dotted_keys_work(tmp_path, project_fmus):
    cfg = load_sweep(_write(tmp_path, "[grid]\ncontroller.w_t = [1.0, 10.0, 100.0]\n"
                                      "plant.friction_scale = [0.5, 1.5]\n"), fmu_dir=project_fmus)
    sets = cfg.parameter_sets()
    assert cfg.varied == ("controller.w_t", "plant.friction_scale") and len(sets) == 6
    assert {(s["controller.w_t"], s["plant.friction_scale"]) for s in sets} == \
        {(a, b) for a in (1.0, 10.0, 100.0) for b in (0.5, 1.5)}


def test_random_draws_are_seeded_and_inside_the_ranges(tmp_path, project_fmus):
    text = "[random]\ncount = 50\nseed = 3\n'controller.w_t' = { low = 0.1, high = 1000.0, log = true }\n"
    a = load_sweep(_write(tmp_path, text), fmu_dir=project_fmus).parameter_sets()
    b = load_sweep(_write(tmp_path, text, "again.toml"), fmu_dir=project_fmus).parameter_sets()
    values = np.array([s["controller.w_t"] for s in a])
    assert a == b and values.min() >= 0.1 and values.max() <= 1000.0
    assert 0.5 < np.mean(np.log10(values) > 1.0) < 0.9  # log-uniform: 2 of 4 decades above 10, not 99 %


def test_task_keys_follow_the_parameter_set_and_stop_time():
    system = Path(SYSTEM)
    k = task_key(system, {"controller.w_t": 10.0}, 3.0)
    assert k == task_key(system, {"controller.w_t": 10.0}, 3.0)
    assert len({k, task_key(system, {"controller.w_t": 11.0}, 3.0), task_key(system, {"controller.w_t": 10.0}, 4.0),
                task_key(system, {}, 3.0)}) == 4


# --- tuning logic --------------------------------------------------------------------------------

def _result(system: str, err: float, *, viol: int = 0, excess: float = 0.0, s_mean: float = 0.9,
            completed: bool = True) -> TaskResult:
    summary = make_summary(err_max_mm=(err / 2, err / 3, err), s_mean=s_mean,
                           violations=dict(theta=viol, tau_excess_max_mNm=excess))
    return TaskResult(key=system, system=Path(f"/x/{system}.toml"), parameters={}, wall_time_s=1.0,
                      status="completed" if completed else "failed: exit 1: boom", summary=summary,
                      error=None if completed else "exit 1: boom")


def test_score_takes_the_worst_system_and_applies_every_constraint():
    spec = TuneSpec(rounds=1, batch=1, seed=0, tau_excess_cap_mnm=0.1, s_mean_min=0.5,
                    ranges={"controller.w_t": ParamRange(low=1.0, high=10.0)})
    varied = ("controller.w_t",)
    ok = score(0, 0, {}, [_result("test1", 0.4), _result("test6", 0.7)], spec, varied)
    assert ok.feasible and ok.objective_mm == 0.7
    for bad, what in ((_result("test6", 0.1, viol=2), "hard-bound"), (_result("test6", 0.1, excess=0.2), "excess"),
                      (_result("test6", 0.1, s_mean=0.2), "s_mean"), (_result("test6", 0.1, completed=False), "boom")):
        c = score(1, 0, {}, [_result("test1", 0.4), bad], spec, varied)
        assert not c.feasible and what in c.reason
    slow = score(2, 0, {}, [_result("test1", 0.4), _result("test6", 0.1, s_mean=0.023996142511406846)], spec, varied)
    assert slow.reason == "test6: s_mean 0.024 < 0.5"  # written for a reader, not Python's repr


def test_proposals_are_seeded_stay_in_range_and_narrow():
    r = ParamRange(low=1e-2, high=1e2, log=True)
    spec = TuneSpec(rounds=3, batch=200, seed=5, tau_excess_cap_mnm=0.1, ranges={"controller.w_t": r})
    center = {"controller.w_t": 1.0}
    first = [p["controller.w_t"] for p in propose(spec, 1, center)]
    second = [p["controller.w_t"] for p in propose(spec, 2, center)]
    assert first == [p["controller.w_t"] for p in propose(spec, 1, center)]
    assert all(1e-2 <= v <= 1e2 for v in first + second)
    assert np.std(np.log(second)) < 0.7 * np.std(np.log(first))  # the spread halves per round


# --- the package ---------------------------------------------------------------------------------

def test_the_task_function_is_pickled_by_its_module_path():
    """Dask sends the function a worker runs as a pickle: a reference to its module and name
    (unpickling gives the very same function), not its code by value."""
    from distributed.protocol.pickle import dumps, loads

    from cosim.tools.sweep import run_task

    assert run_task.__module__ == "cosim.tools.sweep.tasks"
    data = dumps(run_task)
    assert b"cosim.tools.sweep.tasks" in data and loads(data) is run_task


def test_every_re_exported_name_resolves():
    import cosim.tools.sweep as sweep

    for name in sweep.__all__:
        getattr(sweep, name)  # an entry naming the wrong module raises AttributeError
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        sweep.nothing  # noqa: B018


# --- runs on Dask --------------------------------------------------------------------------------

def test_sweep_runs_on_dask_reports_failures_and_resumes(tmp_path, project_fmus, scheduler, saved_figures):
    # N = 0 is an invalid horizon: the controller FMU refuses every step, so that run fails
    path = _write(tmp_path, "stop_time_s = 0.2\n[grid]\n'controller.N' = [0, 10]\n")
    cfg = load_sweep(path, fmu_dir=project_fmus)
    out = tmp_path / "out"
    first = run_sweep(cfg, out, scheduler=scheduler, fmu_dir=project_fmus)
    with (out / RESULTS_CSV).open() as f:
        rows = {r["controller.N"]: r for r in csv.DictReader(f)}
    assert set(rows) == {"0", "10"}
    saved_figures.check(out / RESULTS_PNG, axes=1)  # one panel: the one varied parameter
    good, bad = rows["10"], rows["0"]
    assert good["status"] == "completed" and good["steps"] == "20"
    assert float(good["err_max_mm"]) == max(float(good[f"err_{a}_max_mm"]) for a in "xyz") < 1.0
    assert good["viol_theta"] == good["viol_theta_dot"] == good["viol_theta_ddot"] == "0"
    assert bad["status"].startswith("failed") and "N" in bad["error"] and bad["err_max_mm"] == ""
    assert first.n_failed == 1

    ok_key = next(r.key for r in first.results if r.completed)
    run_json = out / "tasks" / ok_key / "run.json"
    stamp = run_json.stat().st_mtime_ns
    again = run_sweep(cfg, out, scheduler=scheduler, fmu_dir=project_fmus)
    by_status = {r.completed: r for r in again.results}
    assert by_status[True].cached and run_json.stat().st_mtime_ns == stamp  # not rerun
    assert not by_status[False].cached  # a failed task is tried again
    assert [t.key for t in make_tasks(cfg, cfg.parameter_sets(), out, project_fmus)] == [r.key for r in again.results]


def test_tuning_runs_the_paper_weights_and_writes_its_report(tmp_path, project_fmus, scheduler):
    path = _write(tmp_path, "stop_time_s = 0.2\n[tune]\nrounds = 2\nbatch = 1\nseed = 1\ntau_excess_cap_mnm = 0.5\n"
                            "'controller.w_t' = { low = 1.0, high = 1000.0, log = true }\n"
                            "'controller.w_a' = { low = 1e-3, high = 1.0, log = true }\n")
    out = tmp_path / "tune"
    result = run_sweep(load_sweep(path, fmu_dir=project_fmus), out, scheduler=scheduler, fmu_dir=project_fmus)
    tuning = result.tuning
    assert len(tuning.candidates) == 3 and len(result.results) == 3  # paper + 1 per round, one system
    assert tuning.paper.parameters == {k: PAPER_WEIGHTS[k] for k in ("controller.w_t", "controller.w_a")}
    feasible = [c for c in tuning.candidates if c.feasible]
    assert tuning.best is not None and tuning.best.objective_mm == min(c.objective_mm for c in feasible)
    doc = json.loads(tuning.json_path.read_text())
    assert doc["best"]["parameters"] == tuning.best.parameters and len(doc["candidates"]) == 3
    assert "| controller.w_t | 100 |" in tuning.md_path.read_text()


def test_cli_sweep_with_its_own_local_cluster(tmp_path, project_fmus):
    path = _write(tmp_path, "stop_time_s = 0.2\n[random]\ncount = 1\nseed = 0\n"
                            "'plant.friction_scale' = { low = 0.5, high = 1.5 }\n")
    out = tmp_path / "cli"
    proc = subprocess.run([sys.executable, "-m", "cosim", "sweep", str(path), "--out", str(out), "--workers", "1",
                           "--fmu-dir", str(project_fmus)], cwd=REPO_ROOT, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-2000:]
    with (out / RESULTS_CSV).open() as f:
        (row,) = list(csv.DictReader(f))
    assert row["status"] == "completed" and 0.5 <= float(row["plant.friction_scale"]) <= 1.5
    assert "1 runs, 0 failed" in proc.stdout
