"""Weight tuning (``[tune]``): a constrained two-objective search with optuna, evaluated on Dask.

Why optuna: its TPE sampler takes several objectives and constraints at once (``Trial.set_constraint``),
works with a few dozen evaluations (each of ours is seven closed-loop runs), is driven trial by
trial through ask and tell, so our Dask tasks do the evaluating, and its journal storage is an
append-only file that survives a killed process. cma is single-objective (a scalarized target
would hide the front); nevergrad's multi-objective mode has no storage to resume from.

Each trial asks the sampler for the ranged parameters, runs every system of the sweep once (the
paper's tests over their full paths) and tells the sampler the two objectives and two
constraints of :mod:`~cosim.tools.sweep.objectives`. The first trial is the paper's weights,
then the weight presets named in ``start_presets`` (so a new tuning starts from what is known).
``parallel`` trials are in flight at once; a trial's runs are ordinary sweep tasks, so a run that
completed before a kill is not run again. A proposal equal to an earlier completed trial's
parameters is not run and does not count toward ``trials``: it is told as failed with the user
attribute ``duplicate_of`` (the sampler learns nothing new from a point it has seen).

Resuming: the study lives in ``OUT/study.journal``. Run the same sweep into the same folder and
it goes on: a trial that was running when the process died is marked failed (user attribute
``interrupted``), its parameters are queued again, and only the trials still missing from
``trials`` are asked for. Each session seeds the sampler with ``seed`` plus the number of trials
already in the study: a fresh study is reproducible, and a resumed one does not draw the first
session's random proposals again. A study records the rule its trials were judged by
(:data:`JUDGED_BY`); one judged by another rule is not resumed (its told constraints would mix
two definitions). ``OUT/progress.json`` says, after every trial, how many are completed,
running and failed and the best so far; the report is :mod:`~cosim.tools.sweep.tuning_report`.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

from cosim.tools.sweep.cluster import TaskRunner
from cosim.tools.sweep.config import SweepConfig, TuneSpec
from cosim.tools.sweep.errors import SweepConfigError
from cosim.tools.sweep.objectives import PaperTarget, evaluate, target_distance, paper_target
from cosim.tools.sweep.tasks import TaskResult, TaskSpec, completed_result, failed_result, make_tasks
from cosim.tools.sweep.tuning_report import (ATTR_DUPLICATE_OF, ATTR_INTERRUPTED, ATTR_PER_TEST, ATTR_REASON,
                                             trial_counts, write_tuning)
from fmu_controller import controller_spec, weight_presets

log = logging.getLogger(__name__)

#: The controller FMU's defaults of the paper's weights: its parameters' start values.
PAPER_WEIGHTS: Mapping[str, float] = {f"controller.{p.name}": p.start for p in controller_spec.PARAMETERS
                                      if p.name in ("w_p", "w_s", "w_t", "w_a", "w_sigma")}
STUDY_JOURNAL = "study.journal"
#: The names the two constraints of objectives.evaluate are told under.
CONSTRAINT_NAMES = ("hard_bound_violations", "tau_excess_over_cap_mNm")
PROGRESS_JSON = "progress.json"
#: The rule a study's told objectives and constraints follow (objectives.py), kept as a study
#: attribute; change it whenever objectives.evaluate changes what it tells.
JUDGED_BY = "objectives 2: the networks' torque from 0.1 s on within the paper's excess, never above the start's"
ATTR_JUDGED_BY = "judged_by"

def _defaults(spec: TuneSpec) -> dict[str, float]:
    """The first trial: the controller's defaults (the paper's weights) of the ranged parameters
    it has (a plant parameter is left to the sampler)."""
    defaults = controller_spec.default_parameters()
    return {k: float(defaults[k.split(".", 1)[1]]) for k in spec.ranges
            if k.startswith("controller.") and k.split(".", 1)[1] in defaults}


def _preset_start(spec: TuneSpec, name: str) -> dict[str, float]:
    """The ranged parameters of weight preset ``name`` over the defaults (config checked the ranges)."""
    weights = weight_presets.preset(name)
    return {k: float(weights.get(k.split(".", 1)[1], v)) for k, v in _defaults(spec).items()}


def open_study(cfg: SweepConfig, out_dir: Path) -> Any:
    """The sweep's study in ``out_dir/study.journal`` (made, or loaded to resume); interrupted
    trials marked and their parameters queued again; a new study queues the paper's weights and
    the start presets first. The sampler's seed is ``seed`` + the number of trials in the study."""
    import optuna
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend

    spec = cfg.tune
    assert spec is not None
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    storage = JournalStorage(JournalFileBackend(str(Path(out_dir) / STUDY_JOURNAL)))
    study = optuna.create_study(study_name=cfg.name, storage=storage, directions=["minimize", "minimize"],
                                load_if_exists=True)
    study.sampler = optuna.samplers.TPESampler(seed=spec.seed + len(study.trials),
                                               n_startup_trials=spec.startup_trials, multivariate=True)
    if not study.trials:
        study.set_user_attr(ATTR_JUDGED_BY, JUDGED_BY)
        study.enqueue_trial(_defaults(spec))
        for name in spec.start_presets:
            study.enqueue_trial(_preset_start(spec, name))
    elif study.user_attrs.get(ATTR_JUDGED_BY) != JUDGED_BY:
        raise SweepConfigError(f"{Path(out_dir) / STUDY_JOURNAL}: its trials were judged by "
                               f"{study.user_attrs.get(ATTR_JUDGED_BY) or 'an earlier rule'!r}, expected "
                               f"{JUDGED_BY!r}: tune into a new output folder (--out)")
    elif spec.start_presets:
        log.info("tuning: resuming, so start_presets %s are not queued again", list(spec.start_presets))
    for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
        # the process that ran it is gone: its result will never be told
        study._storage.set_trial_user_attr(t._trial_id, ATTR_INTERRUPTED, True)
        study.tell(t.number, state=optuna.trial.TrialState.FAIL)
        study.enqueue_trial(t.params)
    return study


def _duplicate_of(study: Any, trial: Any) -> int | None:
    """The number of an earlier completed trial with the same parameters, or None. A failed one
    may be proposed again: its failure may have been the worker's (a timeout, a lost worker), and
    its completed runs are found by key, not run again."""
    from optuna.trial import TrialState

    for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
        if t.number != trial.number and t.params == trial.params:
            return t.number
    return None


def best_so_far(study: Any, time_factor: float) -> Any | None:
    """The feasible completed trial nearest to meeting both targets (objectives.target_distance)."""
    from optuna.trial import TrialState

    feasible = [t for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
                if t.constraints and all(c <= 0.0 for c in t.constraints.values())]
    return min(feasible, key=lambda t: (target_distance(tuple(t.values), time_factor), t.number), default=None)


@dataclass
class _Trial:
    """A trial in flight: the optuna trial, its tasks and the results gathered so far."""

    trial: Any
    specs: list[TaskSpec]
    results: dict[str, TaskResult] = field(default_factory=dict)

    @property
    def done(self) -> bool:
        return len(self.results) == len(self.specs)


def _tell(study: Any, pending: _Trial, targets: Mapping[str, PaperTarget]) -> None:
    from optuna.trial import TrialState

    ev = evaluate([pending.results[s.key] for s in pending.specs], targets)
    trial = pending.trial
    trial.set_user_attr(ATTR_PER_TEST, dict(ev.per_test))
    trial.set_user_attr(ATTR_REASON, ev.reason)
    if ev.objectives is None:
        study.tell(trial, state=TrialState.FAIL)
    else:
        for name, value in zip(CONSTRAINT_NAMES, ev.constraints):
            trial.set_constraint(name, value)  # the sampler models feasibility from these
        study.tell(trial, list(ev.objectives))


def write_progress(study: Any, spec: TuneSpec, out_dir: Path, running: int, elapsed_s: float) -> dict[str, Any]:
    """``progress.json``: the counts, the budget and the best so far."""
    best = best_so_far(study, spec.time_factor)
    doc = {**trial_counts(study, running), "trials": spec.trials, "elapsed_s": round(elapsed_s, 1),
           "best": None if best is None else {"trial": best.number, "parameters": best.params,
                                              "error_ratio": best.values[0], "time_ratio": best.values[1]}}
    (Path(out_dir) / PROGRESS_JSON).write_text(json.dumps(doc, indent=2) + "\n")
    log.info("tuning: %(completed)d completed, %(running)d running, %(failed)d failed of %(trials)d; best %(best)s", doc)
    return doc


class _Search:
    """The ask/run/tell loop of one tuning session."""

    def __init__(self, cfg: SweepConfig, runner: TaskRunner, fmu_dir: Path,
                 on_done: Callable[[TaskResult], None] | None, on_progress: Callable[[dict], None] | None) -> None:
        self.cfg, self.spec, self.runner, self.fmu_dir = cfg, cfg.tune, runner, fmu_dir
        self.on_done, self.on_progress = on_done, on_progress
        self.targets = {Path(s).stem: paper_target(s) for s in cfg.systems}
        self.study = open_study(cfg, runner.out_dir)
        self.in_flight: dict[int, _Trial] = {}
        self.futures: dict[Any, tuple[int, TaskSpec]] = {}
        self.queue: Any = None  # distributed.as_completed, made with the first future (it needs a client)
        self.results: list[TaskResult] = []
        self.duplicates = 0
        self.started = time.monotonic()

    def _finished_count(self) -> int:
        c = trial_counts(self.study)
        return c["completed"] + c["failed"]

    def _add(self, number: int, result: TaskResult) -> None:
        pending = self.in_flight[number]
        pending.results[result.key] = result
        self.results.append(result)
        if self.on_done is not None:
            self.on_done(result)
        if pending.done:
            del self.in_flight[number]
            _tell(self.study, pending, self.targets)
            doc = write_progress(self.study, self.spec, self.runner.out_dir, len(self.in_flight),
                                 time.monotonic() - self.started)
            if self.on_progress is not None:
                self.on_progress(doc)

    def _ask(self) -> None:
        from optuna.trial import TrialState

        trial = self.study.ask()
        params = {k: trial.suggest_float(k, r.low, r.high, log=r.log) for k, r in self.spec.ranges.items()}
        same = _duplicate_of(self.study, trial)
        if same is not None and self.duplicates < self.spec.trials:
            self.duplicates += 1  # bounded, so a sampler that only repeats itself still ends
            trial.set_user_attr(ATTR_DUPLICATE_OF, same)
            self.study.tell(trial, state=TrialState.FAIL)
            log.info("tuning: trial %d repeats trial %d's parameters: not run", trial.number, same)
            return
        specs = make_tasks(self.cfg, [params], self.fmu_dir, self.runner.store, keep_trajectory=False)
        self.in_flight[trial.number] = _Trial(trial=trial, specs=specs)
        for s in specs:
            submitted = self.runner.submit(s)
            if isinstance(submitted, TaskResult):
                self._add(trial.number, submitted)
            else:
                self.futures[submitted] = (trial.number, s)
                if self.queue is None:
                    from distributed import as_completed

                    self.queue = as_completed()
                self.queue.add(submitted)

    def run(self) -> list[TaskResult]:
        write_progress(self.study, self.spec, self.runner.out_dir, 0, 0.0)
        while True:
            while len(self.in_flight) < self.spec.parallel and \
                    self._finished_count() + len(self.in_flight) < self.spec.trials:
                self._ask()
            if not self.in_flight:
                return self.results
            future = next(self.queue)
            number, s = self.futures.pop(future)
            self._add(number, self.runner.collect(s, future))


def _earlier_results(search: _Search) -> list[TaskResult]:
    """The runs of the trials an earlier (killed) session finished, read back from the results
    folder: results.csv of a resumed tuning lists every trial's runs, not only this session's."""
    seen = {r.key for r in search.results}
    earlier: list[TaskResult] = []
    for trial in search.study.trials:
        finished = trial.state.name in ("COMPLETE", "FAIL") and not trial.user_attrs.get(ATTR_INTERRUPTED)
        if not finished or not trial.params:
            continue  # an interrupted trial was queued again: its runs are this session's
        for spec in make_tasks(search.cfg, [trial.params], search.fmu_dir, search.runner.store,
                               keep_trajectory=False):
            if spec.key in seen:
                continue
            seen.add(spec.key)
            done = completed_result(spec, search.runner.task_dir(spec))
            earlier.append(done if done is not None else failed_result(
                spec, RuntimeError(f"no completed run in an earlier session under this key: it failed (see "
                                   f"{search.runner.task_dir(spec)}), or the FMUs or systems changed since")))
    return earlier


def tune(cfg: SweepConfig, runner: TaskRunner, fmu_dir: Path, on_done: Callable[[TaskResult], None] | None = None,
         on_progress: Callable[[dict], None] | None = None) -> tuple[list[TaskResult], Any]:
    """Run (or resume) the ``[tune]`` search and write its report: (the results of the runs made
    or found in this session, the :class:`~cosim.tools.sweep.tuning_report.TuningResult`)."""
    search = _Search(cfg, runner, fmu_dir, on_done, on_progress)
    results = search.run()
    results = _earlier_results(search) + results
    return results, write_tuning(cfg, search.study, runner.out_dir, search.targets,
                                 wall_time_s=time.monotonic() - search.started)
