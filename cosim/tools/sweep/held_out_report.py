"""The held-out table: ``held_out.{csv,md,json,png}`` and a verdict per weight set.

One row per (path, weight set): the largest tracking error per axis, T_act, s̄, the hard-bound
violations (commanded θ, θ̇, θ̈), the measured torque above its bound and the status. A supervised
stop (the controller's supervisor at its error limit) is a result with the errors up to the stop.

The verdict follows the issue's target for a weight set other than the paper's: on every held-out
path 0 hard-bound violations, and errors no worse than with the paper's weights, per axis, with a
run that ends where the paper's ended (a supervised stop is worse than a completed run).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from cosim.tools.sweep.held_out import PAPER_LABEL, HeldOutRun
from cosim.tools.sweep.tasks import TaskResult
from plant_models.params import STEP_S

COLUMNS = ("path", "weights", "status", "err_x_max_mm", "err_y_max_mm", "err_z_max_mm", "T_act_s", "s_mean",
           "violations", "tau_measured_excess_mNm", "tau_model_abs_max_mNm", "t_end_s", "task")
#: Error ratios within this of 1 are equal (the paper's own run against itself is exactly 1).
_RATIO_TOL = 1e-9


def _status(r: TaskResult) -> str:
    s = r.summary
    if r.completed and s is not None:
        return "completed" if s.T_act_s is not None else f"stop time at xi = {s.xi_end:.3f}"
    if "supervised stop" in r.status:
        return "supervised stop" if s is None else f"supervised stop at t = {s.steps * STEP_S:.1f} s"
    return r.status.splitlines()[0][:160]


def row_of(result: TaskResult, label: str) -> dict[str, Any]:
    s = result.summary
    errs = list(s.err_max_mm) if s is not None and s.err_max_mm is not None else [None] * 3
    v = s.violations if s is not None else None
    hard = None if v is None else sum(n if n is not None else 0 for n in (v.theta, v.theta_dot, v.theta_ddot))
    return {"path": result.system.stem, "weights": label, "status": _status(result),
            "err_x_max_mm": errs[0], "err_y_max_mm": errs[1], "err_z_max_mm": errs[2],
            "T_act_s": s and s.T_act_s, "s_mean": s and s.s_mean, "violations": hard,
            "tau_measured_excess_mNm": v and v.tau_excess_max_mNm,
            "tau_model_abs_max_mNm": s and s.tau_model_abs_max_mNm,
            "t_end_s": None if s is None else round(s.steps * STEP_S, 2), "task": result.key}


def rows_of(run: HeldOutRun) -> list[dict[str, Any]]:
    n = len(run.systems)
    return [row_of(r, run.weights[i // n].label) for i, r in enumerate(run.results)]


def _worse(row: Mapping[str, Any], paper: Mapping[str, Any]) -> tuple[float, str | None]:
    """(largest error ratio to the paper's over axes, why the row is worse or None)."""
    axes = ("err_x_max_mm", "err_y_max_mm", "err_z_max_mm")
    if any(row[a] is None for a in axes):
        return float("inf"), f"{row['path']}: {row['status']}"
    ratio = max((row[a] / paper[a]) if paper[a] else float("inf") for a in axes) if all(
        paper[a] is not None for a in axes) else 0.0
    if row["status"] != "completed" and paper["status"] == "completed":
        return ratio, f"{row['path']}: {row['status']} (paper's weights: completed)"
    if ratio > 1.0 + _RATIO_TOL:
        return ratio, f"{row['path']}: error {ratio:.2f}x the paper's"
    return ratio, None


def verdicts(rows: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per weight set: violations, worst error ratio to the paper's, the reasons and whether it meets the target."""
    paper = {r["path"]: r for r in rows if r["weights"] == PAPER_LABEL}
    out: dict[str, dict[str, Any]] = {}
    for label in dict.fromkeys(r["weights"] for r in rows):
        mine = [r for r in rows if r["weights"] == label]
        violations = sum(r["violations"] or 0 for r in mine)
        judged = [_worse(r, paper[r["path"]]) for r in mine]
        reasons = [why for _, why in judged if why is not None]
        if violations:
            reasons.insert(0, f"{violations} hard-bound violations")
        stops = sum(r["status"] != "completed" for r in mine)
        out[label] = {"violations": violations, "not_completed": stops,
                      "worst_error_ratio": max((q for q, _ in judged), default=None),
                      "meets_target": None if label == PAPER_LABEL else not reasons, "reasons": reasons}
    return out


def verdict_line(label: str, v: Mapping[str, Any]) -> str:
    if label == PAPER_LABEL:
        return (f"{label}: {v['violations']} hard-bound violations, {v['not_completed']} runs not completed "
                f"(the reference)")
    head = "meets the target" if v["meets_target"] else "misses the target"
    why = "" if v["meets_target"] else ": " + "; ".join(v["reasons"])
    return (f"{label}: {head} (0 violations and errors no worse than the paper's weights on every held-out "
            f"path){why}; worst error ratio {v['worst_error_ratio']:.3g}")


def _cell(value: Any) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        return f"{value:.3g}"
    return str(value)


def markdown(run: HeldOutRun, rows: Sequence[Mapping[str, Any]], verdict: Mapping[str, Mapping[str, Any]]) -> str:
    lines = [f"# Held-out paths (seed {run.seed}, {len(run.paths)} drawn + "
             f"{len(run.systems) - len(run.paths)} scenarios)", ""]
    lines += [f"- `{p.name}`: {p.description}, T = {p.parameters['T']:g} s" for p in run.paths]
    lines += [""] + [f"- weights `{w.label}`: " + ", ".join(f"{k.removeprefix('controller.')} = {v:.4g}"
                                                          for k, v in w.parameters.items()) for w in run.weights]
    if run.stop_time_s is not None:
        lines += ["", f"Every run stopped at {run.stop_time_s:g} s (--stop-time)."]
    lines += ["", "| path | weights | status | err x/y/z (mm) | T_act (s) | s̄ | violations | τ meas. excess (mN·m) |",
              "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        errs = "/".join(_cell(r[a]) for a in ("err_x_max_mm", "err_y_max_mm", "err_z_max_mm"))
        lines.append(f"| {r['path']} | {r['weights']} | {r['status']} | {errs} | {_cell(r['T_act_s'])} | "
                     f"{_cell(r['s_mean'])} | {_cell(r['violations'])} | {_cell(r['tau_measured_excess_mNm'])} |")
    lines += ["", "Verdict:", ""] + [f"- {verdict_line(k, v)}" for k, v in verdict.items()]
    return "\n".join(lines) + "\n"


def plot(rows: Sequence[Mapping[str, Any]], path: Path) -> Path:
    """The largest error (over axes) per path, one bar per weight set; a hatched bar did not complete."""
    from matplotlib.figure import Figure

    paths = list(dict.fromkeys(r["path"] for r in rows))
    labels = list(dict.fromkeys(r["weights"] for r in rows))
    fig = Figure(figsize=(max(6.0, 1.1 * len(paths) + 2), 4.2), layout="constrained")
    ax = fig.subplots()
    width = 0.8 / max(len(labels), 1)
    for j, label in enumerate(labels):
        for i, name in enumerate(paths):
            r = next(x for x in rows if x["path"] == name and x["weights"] == label)
            errs = [r[a] for a in ("err_x_max_mm", "err_y_max_mm", "err_z_max_mm") if r[a] is not None]
            ax.bar(i + (j - (len(labels) - 1) / 2) * width, max(errs) if errs else 0.0, width, color=f"C{j}",
                   hatch=None if r["status"] == "completed" else "//", label=label if i == 0 else None)
    ax.set_xticks(np.arange(len(paths)), paths, rotation=30, ha="right", fontsize=7)
    ax.set_ylabel("max |tracking error| (mm)")
    ax.set_title("held-out paths (hatched: not completed)")
    ax.legend(fontsize=7)
    fig.savefig(path, dpi=90)
    return Path(path)


def write_held_out(run: HeldOutRun) -> dict[str, Path]:
    """``held_out.{csv,md,json,png}`` in the run's folder; their paths by suffix."""
    rows, out = rows_of(run), Path(run.out_dir)
    verdict = verdicts(rows)
    files = {ext: out / f"held_out.{ext}" for ext in ("csv", "md", "json", "png")}
    with files["csv"].open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows({k: ("" if r[k] is None else r[k]) for k in COLUMNS} for r in rows)
    files["md"].write_text(markdown(run, rows, verdict))
    doc = {"seed": run.seed, "stop_time_s": run.stop_time_s,
           "paths": [{"name": p.name, "kind": p.kind, "description": p.description,
                      "parameters": dict(p.parameters),
                      "points_m": None if p.points is None else p.points.tolist()} for p in run.paths],
           "weights": {w.label: dict(w.parameters) for w in run.weights}, "rows": rows, "verdict": verdict}
    files["json"].write_text(json.dumps(doc, indent=2) + "\n")
    plot(rows, files["png"])
    return files
