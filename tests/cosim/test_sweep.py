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
from cosim.tools.sweep import (PROGRESS_JSON, RESULTS_CSV, RESULTS_PNG, FileStore, SweepConfigError, TaskResult,
                               TrialRecord, choose, evaluate, load_sweep, make_tasks, pareto_front, run_sweep,
                               task_key, paper_target)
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
    ("[tune]\ntrials = 1\nseed = 0\n'controller.w_t' = { low = 0.0, high = 2.0, log = true }\n",
     r"tune.controller.w_t: low: expected > 0"),
    ("[tune]\ntrials = 2\nseed = 0\ntime_factor = 0.9\n'controller.w_t' = { low = 1.0, high = 2.0 }\n",
     r"tune.time_factor: expected a finite number >= 1, got 0.9"),
    ("[tune]\nseed = 0\n'controller.w_t' = { low = 1.0, high = 2.0 }\n", r"tune.trials: required"),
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


def test_task_keys_follow_the_system_text_its_files_the_parameters_and_stop_time():
    text, files = "a = 1\n", {"X.fmu": "ab" * 32}
    k = task_key(text, files, {"controller.w_t": 10.0}, 3.0)
    assert k == task_key(text, files, {"controller.w_t": 10.0}, 3.0)
    others = {task_key(text, files, {"controller.w_t": 11.0}, 3.0), task_key(text, files, {"controller.w_t": 10.0}, 4.0),
              task_key(text, files, {}, 3.0), task_key("a = 2\n", files, {"controller.w_t": 10.0}, 3.0),
              task_key(text, {"X.fmu": "cd" * 32}, {"controller.w_t": 10.0}, 3.0)}
    assert len(others | {k}) == 6


def test_tasks_carry_the_system_text_and_file_digests_not_paths(tmp_path, project_fmus):
    cfg = load_sweep(_write(tmp_path, "stop_time_s = 0.2\n[grid]\n'controller.w_t' = [1.0, 2.0]\n"),
                     fmu_dir=project_fmus)
    store = FileStore()
    specs = make_tasks(cfg, cfg.parameter_sets(), project_fmus, store)
    assert len(specs) == 2 and specs[0].system_text == Path(SYSTEM).read_text()
    assert set(specs[0].files) == {"TendonMpc.fmu", "MicroIgesPlant.fmu"}
    for name, digest in specs[0].files.items():
        assert store.read(digest) == (project_fmus / name).read_bytes()
    argv = specs[0].argv(tmp_path / "w" / "system.toml", tmp_path / "w" / "run")
    assert argv[0] == sys.executable  # the worker's own interpreter (a venv may live in the repository)
    assert str(project_fmus) not in " ".join(argv[1:]) and str(REPO_ROOT) not in " ".join(argv[1:])


# --- tuning logic --------------------------------------------------------------------------------

def _result(test: int, err: float, *, viol: int = 0, tau_model: float = 0.5, tau_settled: float | None = None,
            T_act: float | None = 30.0, completed: bool = True) -> TaskResult:
    summary = make_summary(err_max_mm=(err / 2, err / 3, err), T_act_s=T_act, tau_model_abs_max_mNm=tau_model,
                           tau_model_settled_max_mNm=tau_model if tau_settled is None else tau_settled,
                           violations=dict(theta=viol))
    return TaskResult(key=f"k{test}", system=Path(f"/x/test{test}.toml"), parameters={}, wall_time_s=1.0,
                      status="completed" if completed else "failed: exit 1: boom", summary=summary,
                      error=None if completed else "exit 1: boom")


@pytest.fixture(scope="module")
def targets():
    return {f"test{n}": paper_target(REPO_ROOT / "systems" / f"test{n}.toml") for n in (1, 6)}


def test_targets_are_the_papers_with_t_min_and_the_start_states_torque(targets):
    t1, t6 = targets["test1"], targets["test6"]
    assert t1.err_mm == (0.5, 0.8, 1.6) and t1.T_act_target_s == 32.1  # the paper's T_act is above T_min
    assert t6.T_min_s > t6.T_act_paper_s == 20.9 and t6.T_act_target_s == t6.T_min_s  # roll-bound test
    # test 1's bound (1 mN.m) is above the start state's torque: one cap for the whole run
    assert t1.tau_start_mNm < 1.0 and t1.tau_cap_start_mNm == t1.tau_cap_settled_mNm == 1.0
    # test 6 (0.5 mN.m, the paper 0.007 above it) starts at the wrist's 0.565 mN.m at rest
    assert t6.tau_cap_settled_mNm == pytest.approx(0.507)
    assert t6.tau_cap_start_mNm == t6.tau_start_mNm == pytest.approx(0.565, abs=1e-3)


def test_a_plant_without_theta0_is_judged_at_the_start_posture_the_loader_gives_it(targets, tmp_path):
    import re

    text = (REPO_ROOT / "systems" / "test6.toml").read_text()
    bare = tmp_path / "test6_bare.toml"
    bare.write_text(re.sub(r"(?m)^theta0_\w+ = .*$", "", text))
    assert "theta0_W" not in bare.read_text()
    assert paper_target(bare).tau_start_mNm == pytest.approx(targets["test6"].tau_start_mNm, abs=1e-6)
    at_zero = tmp_path / "test6_zero.toml"  # a plant given theta0 = 0 starts (and is judged) there
    at_zero.write_text(re.sub(r"(?m)^(theta0_\w+) = .*$", r"\1 = 0.0", text))
    assert paper_target(at_zero).tau_start_mNm < 0.5 < targets["test6"].tau_start_mNm
    only_w = tmp_path / "test6_w.toml"  # as the loader starts it: the given theta0, the FMU's 0 for the rest
    only_w.write_text(re.sub(r"(?m)^theta0_(R|e1|e2|j1) = .*$", "", text))
    from fmu_controller.torque_model import TorqueModel, default_model_path

    theta = np.zeros(5)
    theta[3] = float(re.search(r"(?m)^theta0_W = (.*)$", text).group(1))
    expected = np.max(np.abs(TorqueModel.load(default_model_path()).evaluate(theta, np.zeros(5))))
    assert paper_target(only_w).tau_start_mNm == pytest.approx(expected, abs=1e-12)


def test_evaluate_takes_the_worst_test_and_applies_every_constraint(targets):
    ok = evaluate([_result(1, 0.8, tau_model=0.9), _result(6, 1.0, T_act=12.0)], targets)
    # test 1: x error 0.4 of the paper's 0.5 is the worst ratio; its T_act 30 s of 32.1 the slowest
    assert ok.feasible and ok.objectives == (pytest.approx(0.4 / 0.5), pytest.approx(30.0 / 32.1))
    viol = evaluate([_result(1, 0.8, viol=3, tau_model=0.9), _result(6, 1.0)], targets)
    assert not viol.feasible and viol.constraints[0] == 3 and "test1: 3 hard-bound" in viol.reason
    over = evaluate([_result(1, 0.8, tau_model=1.01), _result(6, 1.0)], targets)
    assert not over.feasible and over.constraints[1] == pytest.approx(0.01) and "test1: the networks'" in over.reason
    for bad, what in ((_result(6, 1.0, completed=False), "boom"), (_result(6, 1.0, T_act=None), "never reached")):
        failed = evaluate([_result(1, 0.8), bad], targets)
        assert failed.objectives is None and what in failed.reason


def test_the_torque_is_judged_after_the_start_transient_and_may_not_rise_above_the_start(targets):
    def over(whole, settled):
        return evaluate([_result(1, 0.8), _result(6, 1.0, tau_model=whole, tau_settled=settled)], targets)

    start = targets["test6"].tau_start_mNm
    leaves = over(start, 0.507)  # the first steps at the start state's torque, then at the paper's
    assert leaves.feasible and leaves.constraints[1] == pytest.approx(0.0, abs=1e-12)
    settled = over(start, 0.52)  # after 0.1 s still above the paper's excess
    assert not settled.feasible and settled.constraints[1] == pytest.approx(0.013)
    worse = over(start + 0.02, 0.5)  # leaving the start state raised it
    assert not worse.feasible and worse.constraints[1] == pytest.approx(0.02)
    assert "test6: the networks' torque 0.02 mN.m above its cap" in worse.reason


def _record(n: int, objectives, constraints=(0.0, 0.0)) -> TrialRecord:
    return TrialRecord(number=n, state="complete", parameters={}, objectives=objectives, constraints=constraints,
                       reason="", per_test={})


def test_an_infeasible_point_is_never_on_the_front_nor_chosen():
    records = [_record(0, (2.0, 2.0)), _record(1, (0.5, 1.2)), _record(2, (0.9, 1.0)), _record(3, (1.5, 0.9)),
               _record(4, (0.1, 0.1), constraints=(1.0, 0.0)),  # dominates all, but violates a hard bound
               _record(5, (0.2, 0.2), constraints=(0.0, 0.02)),  # dominates all, torque over its cap
               TrialRecord(number=6, state="fail", parameters={}, objectives=None, constraints=None, reason="x",
                           per_test={})]
    front, chosen = choose(records, 1.05)
    assert [r.number for r in front] == [1, 2, 3]
    assert chosen.number == 2  # max(0.9, 1.0 / 1.05) is the smallest distance to both targets
    assert pareto_front([(1, 1), (1, 1), (0, 2)]) == [0, 1, 2]  # equal points do not dominate each other
    assert choose(records[4:], 1.05) == ([], None)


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
    specs = make_tasks(cfg, cfg.parameter_sets(), project_fmus, FileStore())
    assert [t.key for t in specs] == [r.key for r in again.results]
    # a summary written before one of today's fields existed is not reused: it is run again
    from cosim.tools.sweep.tasks import completed_result

    ok_spec = next(t for t in specs if t.key == ok_key)
    assert completed_result(ok_spec, out / "tasks" / ok_key) is not None
    summary_json = out / "tasks" / ok_key / "summary.json"
    old = json.loads(summary_json.read_text())
    del old["tau_model_settled_max_mNm"]
    summary_json.write_text(json.dumps(old))
    assert completed_result(ok_spec, out / "tasks" / ok_key) is None


def _fast_test2(tmp_path: Path) -> Path:
    """Test 2 with T = 3 s (a full path in about 300 steps), judged as test 2."""
    text = (REPO_ROOT / "systems" / "test2.toml").read_text().replace("T = 30.0", "T = 3.0")
    path = tmp_path / "test2_fast.toml"
    path.write_text(text.replace("stop_time_s = 120.0", "stop_time_s = 12.0"))
    return path


def _tune_file(tmp_path: Path, trials: int) -> Path:
    path = tmp_path / "tune.toml"
    path.write_text(f'name = "t"\nsystem = "{_fast_test2(tmp_path).as_posix()}"\n[tune]\ntrials = {trials}\n'
                    "parallel = 1\nseed = 1\nstartup_trials = 2\n"
                    "'controller.w_t' = { low = 1e-2, high = 1e3, log = true }\n"
                    "'controller.w_s' = { low = 1.0, high = 1e3, log = true }\n")
    return path


def test_tuning_starts_from_the_papers_weights_and_writes_its_front(tmp_path, project_fmus, scheduler, saved_figures):
    out = tmp_path / "tune"
    result = run_sweep(load_sweep(_tune_file(tmp_path, 2), fmu_dir=project_fmus), out, scheduler=scheduler,
                       fmu_dir=project_fmus)
    tuning = result.tuning
    assert len(tuning.records) == 2 and tuning.paper.parameters == {"controller.w_t": 100.0, "controller.w_s": 10.0}
    assert all(r.feasible for r in tuning.front) and (tuning.chosen is None or tuning.chosen.feasible)
    doc = json.loads(tuning.json_path.read_text())
    assert len(doc["trials"]) == 2 and doc["counts"]["completed"] + doc["counts"]["failed"] == 2
    with tuning.csv_path.open() as f:
        assert len(list(csv.DictReader(f))) == 2
    saved_figures.check(tuning.png_path, axes=1)
    progress = json.loads((out / PROGRESS_JSON).read_text())
    assert progress["running"] == 0 and progress["completed"] + progress["failed"] == 2


class _NoRunner:
    """A TaskRunner that records what it is given and runs nothing."""

    def __init__(self, out_dir: Path) -> None:
        self.out_dir, self.store, self.submitted = out_dir, FileStore(), []

    def submit(self, spec):
        self.submitted.append(spec)
        return TaskResult(key=spec.key, system=spec.system, parameters=dict(spec.parameters), wall_time_s=0.0,
                          status="failed: exit 1: not run here", summary=None, error="not run here")

    def task_dir(self, spec) -> Path:
        return self.out_dir / "tasks" / spec.key


def _ask_and_tell(study, spec, count: int) -> list[dict]:
    asked = []
    for _ in range(count):
        trial = study.ask()
        asked.append({k: trial.suggest_float(k, r.low, r.high, log=r.log) for k, r in spec.ranges.items()})
        study.tell(trial, [1.0, 1.0])
    return asked


def test_a_resumed_tuning_draws_new_proposals_and_never_runs_a_repeated_one(tmp_path, project_fmus):
    """A resumed session once re-drew the first session's random proposals (the sampler's seed
    was the same), so whole trials repeated earlier ones."""
    from cosim.tools.sweep import tuning
    from cosim.tools.sweep.tuning_report import ATTR_DUPLICATE_OF, trial_counts

    cfg = load_sweep(_tune_file(tmp_path, 10), fmu_dir=project_fmus)
    out = tmp_path / "t"
    out.mkdir()
    first = _ask_and_tell(tuning.open_study(cfg, out), cfg.tune, 4)  # the paper's weights, then 3 draws
    again = _ask_and_tell(tuning.open_study(cfg, out), cfg.tune, 3)
    assert not [p for p in again if p in first], (first, again)
    runner = _NoRunner(out)
    search = tuning._Search(cfg, runner, project_fmus, None, None)
    search.study.enqueue_trial(first[2])  # the sampler proposes trial 2's parameters once more
    search._ask()
    last = search.study.trials[-1]
    assert last.user_attrs[ATTR_DUPLICATE_OF] == 2 and not runner.submitted and not search.in_flight
    counts = trial_counts(search.study)
    assert counts["duplicates"] == 1 and counts["completed"] == 7  # not counted toward the budget
    search._ask()  # a new proposal is run
    assert len(runner.submitted) == 1 and ATTR_DUPLICATE_OF not in search.study.trials[-1].user_attrs


_WEIGHT_RANGES = {"w_p": (1e6, 1e10), "w_s": (1.0, 1e3), "w_t": (1e-3, 1e3), "w_a": (1e-4, 1.0),
                  "posture_weight": (1e2, 1e5)}


def _preset_tune_file(tmp_path: Path, ranges: dict) -> Path:
    path = tmp_path / "tune_presets.toml"
    path.write_text(f'name = "t"\nsystem = "{_fast_test2(tmp_path).as_posix()}"\n[tune]\ntrials = 3\nseed = 1\n'
                    "start_presets = ['tuned']\n" + "".join(
                        f"'controller.{k}' = {{ low = {lo!r}, high = {hi!r}, log = true }}\n"
                        for k, (lo, hi) in ranges.items()))
    return path


def test_start_presets_are_queued_after_the_papers_weights_and_checked(tmp_path, project_fmus):
    from cosim.tools.sweep import tuning
    from fmu_controller import controller_spec
    from fmu_controller.weight_presets import preset

    cfg = load_sweep(_preset_tune_file(tmp_path, _WEIGHT_RANGES), fmu_dir=project_fmus)
    out = tmp_path / "t"
    out.mkdir()
    asked = _ask_and_tell(tuning.open_study(cfg, out), cfg.tune, 2)
    defaults = controller_spec.default_parameters()
    assert asked[0] == {f"controller.{k}": defaults[k] for k in _WEIGHT_RANGES}  # the paper's weights
    assert asked[1] == {f"controller.{k}": v for k, v in preset("tuned").items()}  # the preset, whole
    text = _preset_tune_file(tmp_path, _WEIGHT_RANGES).read_text()
    for bad, what in ((text.replace("['tuned']", "['nope']"), "expected one of"),
                      (text.replace("['tuned']", "'tuned'"), "expected a list"),
                      (text.replace("'controller.w_t' = { low = 0.001", "'controller.w_t' = { low = 1.0"),
                       "w_t = 0.332, expected a value inside its range"),
                      (_preset_tune_file(tmp_path, {k: v for k, v in _WEIGHT_RANGES.items() if k != "posture_weight"})
                       .read_text(), r"sets \['controller.posture_weight'\], which \[tune\] does not range")):
        path = tmp_path / "bad.toml"
        path.write_text(bad)
        with pytest.raises(SweepConfigError, match="tune.start_presets: .*" + what):
            load_sweep(path, fmu_dir=project_fmus)


def test_a_study_judged_by_another_rule_is_not_resumed(tmp_path, project_fmus):
    from cosim.tools.sweep import tuning

    cfg = load_sweep(_tune_file(tmp_path, 3), fmu_dir=project_fmus)
    out = tmp_path / "t"
    out.mkdir()
    study = tuning.open_study(cfg, out)
    _ask_and_tell(study, cfg.tune, 1)
    assert tuning.open_study(cfg, out).user_attrs[tuning.ATTR_JUDGED_BY] == tuning.JUDGED_BY  # resumes
    study.set_user_attr(tuning.ATTR_JUDGED_BY, "objectives 1")
    with pytest.raises(SweepConfigError, match="judged by 'objectives 1', expected .*new output folder"):
        tuning.open_study(cfg, out)


def test_a_killed_tuning_resumes_from_its_journal(tmp_path, project_fmus):
    """SIGKILL the whole CLI (its cluster too) once a trial is told; the same command finishes the
    budget, keeps the told trial and reruns none of its runs."""
    import os
    import signal
    import time

    path, out = _tune_file(tmp_path, 3), tmp_path / "resume"
    argv = [sys.executable, "-m", "cosim", "sweep", str(path), "--out", str(out), "--workers", "1",
            "--fmu-dir", str(project_fmus)]
    proc = subprocess.Popen(argv, cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    deadline = time.monotonic() + 240
    try:
        while time.monotonic() < deadline:
            if proc.stdout.readline().startswith("tuning: "):  # printed once a trial is told
                break
        else:
            pytest.fail("no trial was told within 240 s")
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    first = json.loads((out / PROGRESS_JSON).read_text())
    told = first["completed"] + first["failed"]
    assert told >= 1 and (out / "study.journal").is_file()
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("tasks/*/run.json")}
    again = subprocess.run(argv, cwd=REPO_ROOT, capture_output=True, text=True, timeout=300)
    assert again.returncode in (0, 1), again.stdout[-2000:] + again.stderr[-2000:]
    doc = json.loads((out / "tuning.json").read_text())
    assert doc["counts"]["completed"] + doc["counts"]["failed"] == 3
    assert doc["trials"][0]["parameters"] == {"controller.w_t": 100.0, "controller.w_s": 10.0}
    assert all(p.stat().st_mtime_ns == t for p, t in stamps.items())  # nothing completed was rerun
    with (out / RESULTS_CSV).open() as f:  # every trial's run, the killed session's too
        listed = {r["task"] for r in csv.DictReader(f)}
    assert {p.parent.name for p in stamps} <= listed == {p.name for p in (out / "tasks").iterdir()}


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
