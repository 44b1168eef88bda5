"""The sweep's table: one ``results.csv`` row per task (:data:`RESULT_COLUMNS` after the varied
parameters) and ``results.png`` (the largest tracking error against each varied parameter)."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from cosim.tools.sweep.config import SweepConfig
from cosim.tools.sweep.tasks import TaskResult

#: Columns of results.csv after ``task``, ``system`` and the varied parameters.
RESULT_COLUMNS = ("status", "err_x_max_mm", "err_y_max_mm", "err_z_max_mm", "err_max_mm", "s_mean", "T_act_s",
                  "tau_abs_max_mNm", "viol_theta", "viol_theta_dot", "viol_theta_ddot", "tau_excess_max_mNm",
                  "steps", "wall_time_s", "cached", "error")
RESULTS_CSV = "results.csv"
RESULTS_PNG = "results.png"


def result_row(result: TaskResult, varied: Sequence[str]) -> dict[str, Any]:
    """One results.csv row: task, system, the varied parameters, then :data:`RESULT_COLUMNS`."""
    s = result.summary if result.completed else None
    errs = list(s.err_max_mm or (None, None, None)) if s is not None else [None, None, None]
    v = s.violations if s is not None else None
    row: dict[str, Any] = {"task": result.key, "system": result.system.stem}
    row.update({k: result.parameters.get(k) for k in varied})
    row.update({
        "status": "completed" if result.completed else result.status,
        "err_x_max_mm": errs[0], "err_y_max_mm": errs[1], "err_z_max_mm": errs[2],
        "err_max_mm": max(errs) if all(e is not None for e in errs) else None,
        "s_mean": s and s.s_mean, "T_act_s": s and s.T_act_s, "tau_abs_max_mNm": s and s.tau_abs_max_mNm,
        "viol_theta": v and v.theta, "viol_theta_dot": v and v.theta_dot, "viol_theta_ddot": v and v.theta_ddot,
        "tau_excess_max_mNm": v and v.tau_excess_max_mNm, "steps": s and s.steps,
        "wall_time_s": round(result.wall_time_s, 3), "cached": result.cached, "error": result.error,
    })
    return row


def write_results_csv(rows: Sequence[Mapping[str, Any]], varied: Sequence[str], path: Path) -> Path:
    header = ["task", "system", *varied, *RESULT_COLUMNS]
    with Path(path).open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for r in rows:
            w.writerow(["" if r.get(c) is None else (repr(r[c]) if isinstance(r[c], float) else r[c])
                        for c in header])
    return Path(path)


def plot_results(rows: Sequence[Mapping[str, Any]], varied: Sequence[str], path: Path, *, title: str = "") -> Path:
    """One panel per varied parameter: the largest tracking error (mm) of each run against it,
    one marker colour per system; failed runs as red crosses on the axis."""
    from matplotlib.figure import Figure

    n = max(len(varied), 1)
    fig = Figure(figsize=(4.5 * n, 3.8), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, n, squeeze=False)[0])
    systems = sorted({r["system"] for r in rows})
    for ax, name in zip(axes, varied):
        numeric = [r for r in rows if isinstance(r.get(name), (int, float)) and not isinstance(r.get(name), bool)]
        for system in systems:
            pts = [(r[name], r["err_max_mm"]) for r in numeric
                   if r["system"] == system and r["err_max_mm"] is not None]
            if pts:
                ax.plot(*zip(*pts), "o", label=system)
        failed = [r[name] for r in numeric if r["err_max_mm"] is None]
        if failed:
            ax.plot(failed, [0.0] * len(failed), "x", color="red", label="failed")
        values = [float(r[name]) for r in numeric]
        if values and min(values) > 0 and max(values) / min(values) > 20:
            ax.set_xscale("log")
        ax.set_xlabel(name)
        ax.set_ylabel("max |tracking error| (mm)")
        ax.legend(fontsize=7)
    fig.suptitle(title or "sweep: largest tracking error per run")
    fig.savefig(path, dpi=90)
    return Path(path)


def write_table(cfg: SweepConfig, results: Sequence[TaskResult], out_dir: Path) -> tuple[list[dict], Path, Path]:
    """results.csv and results.png in ``out_dir``: (the rows, the csv path, the png path)."""
    rows = [result_row(r, cfg.varied) for r in results]
    csv_path = write_results_csv(rows, cfg.varied, Path(out_dir) / RESULTS_CSV)
    png_path = plot_results(rows, cfg.varied, Path(out_dir) / RESULTS_PNG, title=f"sweep {cfg.name}")
    return rows, csv_path, png_path
