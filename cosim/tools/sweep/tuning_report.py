"""The report of a tuning study: every trial, the Pareto front of the feasible ones, the chosen point.

Written beside the sweep's table: ``tuning.json`` (the budget, the counts, the targets, every
trial with its per-test numbers, the front, the chosen point), ``front.csv`` (one row per
trial), ``front.png`` (error ratio against time ratio: feasible, infeasible, the front, the
paper's weights and the chosen point, with the targets drawn) and ``tuning.md``.

The front holds only feasible completed trials (0 hard-bound violations, torque within its
cap): an infeasible trial is never on it and never chosen, whatever its objectives. The chosen
point is the feasible trial with the smallest :func:`~cosim.tools.sweep.objectives.target_distance`;
it meets the targets when that distance is <= 1.
"""

from __future__ import annotations

import csv
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

from cosim.tools.sweep.config import SweepConfig
from cosim.tools.sweep.objectives import PaperTarget, pareto_front, target_distance

TUNING_JSON, TUNING_MD, FRONT_CSV, FRONT_PNG = "tuning.json", "tuning.md", "front.csv", "front.png"

#: User attributes a trial carries (JSON in the study's journal).
ATTR_PER_TEST, ATTR_REASON, ATTR_INTERRUPTED = "per_test", "reason", "interrupted"
#: A proposal that repeated an earlier trial's parameters (the number): not run, not counted.
ATTR_DUPLICATE_OF = "duplicate_of"


def _state(t: Any) -> str:
    """complete, fail, running, ... as optuna says, or interrupted / duplicate (failed by us)."""
    if t.user_attrs.get(ATTR_INTERRUPTED):
        return "interrupted"
    return "duplicate" if t.user_attrs.get(ATTR_DUPLICATE_OF) is not None else t.state.name.lower()


def trial_counts(study: Any, running: int = 0) -> dict[str, int]:
    """{completed, failed, interrupted, duplicates, running} of a study (running: trials in
    flight here). Only completed and failed trials count toward the budget."""
    states = [_state(t) for t in study.get_trials(deepcopy=False)]
    return {"completed": states.count("complete"), "failed": states.count("fail"),
            "interrupted": states.count("interrupted"), "duplicates": states.count("duplicate"), "running": running}


@dataclass(frozen=True, kw_only=True)
class TrialRecord:
    """One trial as the report sees it; ``objectives`` (error ratio, time ratio) and
    ``constraints`` are None for a failed trial."""

    number: int
    state: str
    parameters: Mapping[str, float]
    objectives: tuple[float, float] | None
    constraints: tuple[float, float] | None
    reason: str
    per_test: Mapping[str, Any]

    @property
    def feasible(self) -> bool:
        return self.objectives is not None and self.constraints is not None and all(c <= 0 for c in self.constraints)


@dataclass(frozen=True, kw_only=True)
class TuningResult:
    records: tuple[TrialRecord, ...]
    front: tuple[TrialRecord, ...]
    chosen: TrialRecord | None
    meets_targets: bool
    counts: Mapping[str, int]
    json_path: Path
    md_path: Path
    csv_path: Path
    png_path: Path

    @property
    def paper(self) -> TrialRecord | None:
        return self.records[0] if self.records else None


def records_of(study: Any) -> list[TrialRecord]:
    out = []
    for t in study.get_trials(deepcopy=False):
        state = _state(t)
        constraints = list(t.constraints.values()) if t.constraints else None
        out.append(TrialRecord(number=t.number, state=state, parameters=dict(t.params),
                               objectives=tuple(t.values) if t.values is not None else None,
                               constraints=tuple(constraints) if constraints is not None else None,
                               reason=t.user_attrs.get(ATTR_REASON, ""), per_test=t.user_attrs.get(ATTR_PER_TEST, {})))
    return out


def choose(records: Sequence[TrialRecord], time_factor: float) -> tuple[list[TrialRecord], TrialRecord | None]:
    """(the Pareto front of the feasible trials, sorted by error ratio; the chosen trial or None)."""
    feasible = [r for r in records if r.feasible]
    front = [feasible[i] for i in pareto_front([r.objectives for r in feasible])]
    chosen = min(feasible, key=lambda r: (target_distance(r.objectives, time_factor), r.number), default=None)
    return sorted(front, key=lambda r: r.objectives), chosen


def write_tuning(cfg: SweepConfig, study: Any, out_dir: Path, targets: Mapping[str, PaperTarget], *,
                 wall_time_s: float) -> TuningResult:
    spec = cfg.tune
    assert spec is not None
    out_dir = Path(out_dir)
    records = records_of(study)
    front, chosen = choose(records, spec.time_factor)
    meets = chosen is not None and target_distance(chosen.objectives, spec.time_factor) <= 1.0
    counts = trial_counts(study)
    doc = {"sweep": str(cfg.path), "systems": [str(s) for s in cfg.systems], "optimizer": "optuna TPESampler "
           "(multivariate, constraints told per trial), two objectives", "budget": {"trials": spec.trials,
           "parallel": spec.parallel, "startup_trials": spec.startup_trials, "seed": spec.seed,
           "wall_time_s_this_session": round(wall_time_s, 1)}, "counts": counts,
           "objectives": ["max over tests and axes of error / the paper's error",
                          "max over tests of T_act / max(the paper's T_act, T_min)"],
           "constraints": ["hard-bound violations over all tests (<= 0)",
                           "max over tests of the networks' torque - its cap, mN.m (<= 0): from t = 0.1 s on the "
                           "cap is the bound plus the paper's excess; over the whole run the larger of that and "
                           "the start state's torque"],
           "time_factor": spec.time_factor, "targets": {k: {**asdict(t), "T_act_target_s": t.T_act_target_s,
                                                              "tau_cap_settled_mNm": t.tau_cap_settled_mNm,
                                                              "tau_cap_start_mNm": t.tau_cap_start_mNm}
                                                          for k, t in targets.items()},
           "meets_targets": meets, "chosen": asdict(chosen) if chosen else None,
           "front": [r.number for r in front], "trials": [asdict(r) for r in records]}
    json_path = out_dir / TUNING_JSON
    json_path.write_text(json.dumps(doc, indent=2, default=str) + "\n")
    csv_path = _write_csv(records, front, chosen, cfg.varied, out_dir / FRONT_CSV)
    png_path = plot_front(records, front, chosen, spec.time_factor, out_dir / FRONT_PNG)
    md_path = out_dir / TUNING_MD
    md_path.write_text("\n".join(_markdown(cfg, records, front, chosen, meets, counts)) + "\n")
    return TuningResult(records=tuple(records), front=tuple(front), chosen=chosen, meets_targets=meets, counts=counts,
                        json_path=json_path, md_path=md_path, csv_path=csv_path, png_path=png_path)


def _write_csv(records: Sequence[TrialRecord], front: Sequence[TrialRecord], chosen: TrialRecord | None,
               varied: Sequence[str], path: Path) -> Path:
    on_front = {r.number for r in front}
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["trial", "state", *varied, "error_ratio", "time_ratio", "violations", "tau_excess_over_cap_mNm",
                    "feasible", "on_front", "chosen", "reason"])
        for r in records:
            obj = r.objectives or ("", "")
            con = r.constraints or ("", "")
            w.writerow([r.number, r.state, *(r.parameters.get(k, "") for k in varied), *obj, *con, r.feasible,
                        r.number in on_front, chosen is not None and r.number == chosen.number, r.reason])
    return path


def plot_front(records: Sequence[TrialRecord], front: Sequence[TrialRecord], chosen: TrialRecord | None,
               time_factor: float, path: Path) -> Path:
    """Error ratio against time ratio of every judged trial; the targets as dashed lines."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import FuncFormatter

    fig = Figure(figsize=(6.5, 4.8), layout="constrained")
    ax = fig.subplots()
    for label, style, pts in (
            ("feasible", dict(marker="o", color="tab:blue", ls=""), [r for r in records if r.feasible]),
            ("infeasible", dict(marker="x", color="tab:red", ls=""),
             [r for r in records if r.objectives is not None and not r.feasible])):
        if pts:
            ax.plot([r.objectives[1] for r in pts], [r.objectives[0] for r in pts], label=label, **style)
    if front:
        ax.plot([r.objectives[1] for r in front], [r.objectives[0] for r in front], "-", color="tab:blue",
                alpha=0.5, label="Pareto front")
    paper = records[0] if records and records[0].objectives is not None else None
    if paper is not None:
        ax.plot(paper.objectives[1], paper.objectives[0], "s", color="black", mfc="none", ms=10,
                label="the paper's weights")
    if chosen is not None:
        ax.plot(chosen.objectives[1], chosen.objectives[0], "*", color="gold", mec="black", ms=16, label="chosen")
    for r in front:  # the front's points sit close together: name them
        ax.annotate(str(r.number), (r.objectives[1], r.objectives[0]), textcoords="offset points", xytext=(6, -3),
                    fontsize=7)
    ax.axhline(1.0, ls="--", color="grey")
    ax.axvline(time_factor, ls="--", color="grey")
    # log axes: the ratios span decades (errors of 0.04 to 2x the paper's), the front the lowest one
    ax.set_xscale("log")
    ax.set_yscale("log")
    plain = FuncFormatter(lambda v, _: f"{v:g}")  # 1.5, not 1.5x10^0
    for axis in (ax.xaxis, ax.yaxis):
        axis.set_major_formatter(plain)
        axis.set_minor_formatter(plain)
    ax.set_xlabel("max over tests of T_act / max(paper's T_act, T_min) (log)")
    ax.set_ylabel("max over tests, axes of error / paper's error (log)")
    ax.set_title("weight tuning: the seven tests over their full paths")
    ax.legend(fontsize=8, loc="center right")
    fig.savefig(path, dpi=90)
    return Path(path)


def _fmt(v: Any) -> str:
    return "–" if v is None else (f"{v:.3g}" if isinstance(v, float) else str(v))


def _markdown(cfg: SweepConfig, records: Sequence[TrialRecord], front: Sequence[TrialRecord],
              chosen: TrialRecord | None, meets: bool, counts: Mapping[str, int]) -> list[str]:
    lines = [f"# Weight tuning: {cfg.name}", "",
             f"Trials: {counts['completed']} completed, {counts['failed']} failed, {counts['interrupted']} "
             f"interrupted (rerun), {counts['duplicates']} repeated proposals (not run). "
             f"Systems: {', '.join(s.stem for s in cfg.systems)}.",
             f"Chosen: {'trial ' + str(chosen.number) if chosen else 'none feasible'}; "
             f"{'meets' if meets else 'does not meet'} both targets.", "",
             "| trial | " + " | ".join(cfg.varied) + " | error ratio | time ratio | feasible |",
             "|---|" + "---|" * (len(cfg.varied) + 3)]
    shown = ([records[0]] if records else []) + [r for r in front if not records or r.number != records[0].number]
    for r in shown:
        tag = " (paper)" if r is records[0] else (" (chosen)" if chosen is not None and r.number == chosen.number else "")
        obj = r.objectives or (None, None)
        lines.append(f"| {r.number}{tag} | " + " | ".join(_fmt(r.parameters.get(k)) for k in cfg.varied) +
                     f" | {_fmt(obj[0])} | {_fmt(obj[1])} | {r.feasible} |")
    if chosen is not None:
        lines += ["", "| test | err x/y/z (mm) | T_act (s) | target (s) | |Γ̃|max from 0.1 s (mN·m) | cap | "
                  "|Γ̃|max whole run | cap | violations |", "|---|---|---|---|---|---|---|---|---|"]
        for k, t in chosen.per_test.items():
            lines.append(f"| {k} | {'/'.join(_fmt(e) for e in t['err_mm'])} | {_fmt(t['T_act_s'])} | "
                         f"{_fmt(t['T_act_target_s'])} | {_fmt(t.get('tau_model_settled_max_mNm'))} | "
                         f"{_fmt(t.get('tau_cap_settled_mNm'))} | {_fmt(t['tau_model_abs_max_mNm'])} | "
                         f"{_fmt(t.get('tau_cap_start_mNm'))} | {t['violations']} |")
    return lines
