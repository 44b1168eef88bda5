"""Weight tuning (``[tune]``): a seeded search for the controller weights with the smallest
largest tracking error, and its report.

Round 0 runs the controller's defaults (the paper's weights) and ``batch`` log-uniform draws
from the ranges; each later round draws ``batch`` candidates around the best so far (Gaussian in
log space, the spread halving every round). Every candidate runs on every system. A candidate is
feasible when all its runs completed with 0 hard-bound violations (commanded θ, θ̇, θ̈), a
measured torque excess of at most ``tau_excess_cap_mnm`` and a mean path speed of at least
``s_mean_min`` (a controller that stands still tracks perfectly); the best feasible candidate has
the smallest largest error over axes and systems. Written to ``tuning.json`` and ``tuning.md``,
beside the sweep's table.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from cosim.tools.sweep.cluster import run_tasks
from cosim.tools.sweep.config import SweepConfig, TuneSpec
from cosim.tools.sweep.results import result_row
from cosim.tools.sweep.tasks import TaskResult, make_tasks, task_key
from fmu_controller import controller_spec

log = logging.getLogger(__name__)

#: The controller FMU's defaults of the paper's weights: its parameters' start values.
PAPER_WEIGHTS: Mapping[str, float] = {f"controller.{p.name}": p.start for p in controller_spec.PARAMETERS
                                      if p.name in ("w_p", "w_s", "w_t", "w_a")}


@dataclass(frozen=True, kw_only=True)
class Candidate:
    """One tuned parameter set and how it did on every system.

    Attributes:
        objective_mm: the largest tracking error over axes and systems (None if a run failed).
        feasible: every run completed within the constraints (see the module docstring).
        reason: why not, when not.
        per_system: {system stem: results.csv row} of its runs.
    """

    index: int
    round: int
    parameters: Mapping[str, float]
    objective_mm: float | None
    feasible: bool
    reason: str
    per_system: Mapping[str, Mapping[str, Any]]


@dataclass(frozen=True, kw_only=True)
class TuningResult:
    paper: Candidate
    best: Candidate | None
    candidates: tuple[Candidate, ...]
    json_path: Path
    md_path: Path


def score(index: int, round_: int, params: Mapping[str, float], results: Sequence[TaskResult],
          spec: TuneSpec, varied: Sequence[str]) -> Candidate:
    """A :class:`Candidate` from its runs (one per system): objective and feasibility."""
    rows = {r.system.stem: result_row(r, varied) for r in results}
    reasons = []
    errs = []
    for system, row in rows.items():
        if row["status"] != "completed":
            reasons.append(f"{system}: {row['status']}")
            continue
        errs.append(row["err_max_mm"])
        hard = [row[k] for k in ("viol_theta", "viol_theta_dot", "viol_theta_ddot")]
        if any(v is None or v > 0 for v in hard):
            reasons.append(f"{system}: hard-bound violations {hard}")
        excess = row["tau_excess_max_mNm"]
        if excess is None or excess > spec.tau_excess_cap_mnm:
            reasons.append(f"{system}: torque excess {_fmt(excess)} mN.m > cap {spec.tau_excess_cap_mnm:g}")
        s_mean = row["s_mean"]
        if s_mean is None or s_mean < spec.s_mean_min:
            reasons.append(f"{system}: s_mean {_fmt(s_mean)} < {spec.s_mean_min:g}")
    ok = len(errs) == len(rows) and all(e is not None for e in errs)
    objective = max(errs) if ok and errs else None
    return Candidate(index=index, round=round_, parameters=dict(params), objective_mm=objective,
                     feasible=not reasons and objective is not None, reason="; ".join(reasons), per_system=rows)


def _rank(c: Candidate) -> tuple:
    return (not c.feasible, c.objective_mm is None, c.objective_mm if c.objective_mm is not None else 0.0, c.index)


def propose(spec: TuneSpec, round_: int, center: Mapping[str, float] | None) -> list[dict[str, float]]:
    """Round ``round_``'s ``batch`` candidates: log-uniform draws in round 0 (or without a
    center), else Gaussian around ``center`` in the ranges' unit (log) coordinates with a spread
    of 0.25 / 2**(round - 1), clipped to the ranges. Seeded by (seed, round)."""
    rng = np.random.default_rng([spec.seed, round_])
    if round_ == 0 or center is None:
        return [{k: r.draw(rng) for k, r in spec.ranges.items()} for _ in range(spec.batch)]
    sigma = 0.25 / 2 ** (round_ - 1)
    out = []
    for _ in range(spec.batch):
        out.append({k: r.from_unit(r.to_unit(min(max(center[k], r.low), r.high)) + rng.normal(0.0, sigma))
                    for k, r in spec.ranges.items()})
    return out


def tune(cfg: SweepConfig, out_dir: Path, client: Any, fmu_dir: Path, progress: bool,
         on_done: Callable[[TaskResult], None] | None) -> tuple[list[TaskResult], TuningResult]:
    """Run the ``[tune]`` search on ``client`` and write tuning.json/.md: (every task's result,
    in run order; the tuning result)."""
    spec = cfg.tune
    assert spec is not None
    paper = {k: PAPER_WEIGHTS.get(k, spec.ranges[k].from_unit(0.5)) for k in spec.ranges}
    candidates: list[Candidate] = []
    all_results: list[TaskResult] = []
    best: Candidate | None = None
    for round_ in range(spec.rounds):
        center = best.parameters if best is not None and best.objective_mm is not None else None
        batch = ([paper] if round_ == 0 else []) + propose(spec, round_, center)
        specs = make_tasks(cfg, batch, out_dir, fmu_dir)
        results = {r.key: r for r in run_tasks(specs, client, progress=progress, on_done=on_done)}
        all_results += [results[s.key] for s in specs]
        for params in batch:
            runs = [results[task_key(system, params, cfg.stop_time_s)] for system in cfg.systems]
            candidates.append(score(len(candidates), round_, params, runs, spec, cfg.varied))
        best = min(candidates, key=_rank)
        log.info("tuning round %d: best %s (%s mm)", round_, best.parameters, best.objective_mm)
    paper_candidate = candidates[0]
    winner = best if best is not None and best.feasible else None
    json_path, md_path = write_tuning(cfg, paper_candidate, winner, candidates, out_dir)
    return all_results, TuningResult(paper=paper_candidate, best=winner, candidates=tuple(candidates),
                                     json_path=json_path, md_path=md_path)


def _fmt(v: Any) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def write_tuning(cfg: SweepConfig, paper: Candidate, best: Candidate | None, candidates: Sequence[Candidate],
                 out_dir: Path) -> tuple[Path, Path]:
    """tuning.json (everything) and tuning.md (the best weights against the paper's)."""
    spec = cfg.tune
    assert spec is not None
    doc = {"sweep": str(cfg.path), "systems": [str(s) for s in cfg.systems], "stop_time_s": cfg.stop_time_s,
           "objective": "min over candidates of the largest |tracking error| over x/y/z and systems (mm)",
           "constraints": {"hard_bound_violations": 0, "tau_excess_cap_mnm": spec.tau_excess_cap_mnm,
                           "s_mean_min": spec.s_mean_min},
           "search": {"rounds": spec.rounds, "batch": spec.batch, "seed": spec.seed,
                      "ranges": {k: asdict(r) for k, r in spec.ranges.items()}},
           "paper": asdict(paper), "best": asdict(best) if best is not None else None,
           "candidates": [asdict(c) for c in candidates]}
    json_path = Path(out_dir) / "tuning.json"
    json_path.write_text(json.dumps(doc, indent=2, default=str) + "\n")
    md_path = Path(out_dir) / "tuning.md"
    md_path.write_text("\n".join(_tuning_markdown(cfg, spec, paper, best, candidates)) + "\n")
    return json_path, md_path


def _tuning_markdown(cfg: SweepConfig, spec: TuneSpec, paper: Candidate, best: Candidate | None,
                     candidates: Sequence[Candidate]) -> list[str]:
    """The lines of tuning.md: the search, the weights, the runs of the paper's and the best."""
    lines = [f"# Weight tuning: {cfg.name}", "",
             f"Systems: {', '.join(s.stem for s in cfg.systems)}; stop time {_fmt(cfg.stop_time_s)} s; "
             f"{len(candidates)} candidates in {spec.rounds} rounds of {spec.batch} (seed {spec.seed}), plus the "
             f"paper's weights. Objective: the largest |tracking error| over x/y/z and systems. Feasible: 0 "
             f"hard-bound violations, measured torque excess <= {spec.tau_excess_cap_mnm:g} mN·m, "
             f"s̄ >= {spec.s_mean_min:g} on every system.", "",
             "| weight | paper | best |", "|---|---|---|"]
    for k in cfg.varied:
        lines.append(f"| {k} | {_fmt(paper.parameters.get(k))} | "
                     f"{_fmt(best.parameters.get(k)) if best is not None else '–'} |")
    lines += ["", "| candidate | system | max err (mm) | s̄ | τ excess (mN·m) | hard violations |",
              "|---|---|---|---|---|---|"]
    for label, cand in (("paper", paper), ("best", best)):
        if cand is None:
            lines.append(f"| {label} | – | no feasible candidate | | | |")
            continue
        for system, row in cand.per_system.items():
            viol = "/".join(_fmt(row.get(k)) for k in ("viol_theta", "viol_theta_dot", "viol_theta_ddot"))
            lines.append(f"| {label} (#{cand.index}) | {system} | {_fmt(row.get('err_max_mm'))} | "
                         f"{_fmt(row.get('s_mean'))} | {_fmt(row.get('tau_excess_max_mNm'))} | {viol} |")
    if not paper.feasible:
        lines += ["", f"The paper's weights are not feasible here: {paper.reason}."]
    return lines
