"""The HIL soak's outputs: soak.json (the rows), soak.md (their tables and every target's verdict),
soak.png, and the verdict table the command prints.

The rows come from :mod:`cosim.tools.soak_rows` (see there for every key), the checks from
:mod:`cosim.tools.soak_verdicts`; both modules' public names are re-exported here, where the soak
and its callers have always found them. A missing value is written ``n/a``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, Sequence

from cosim.tools.soak_rows import (LINK_COMPONENT, OUTCOMES, ROW_KEYS, STEP_S, VIOLATION_KEYS, CsvFacts, build_row,
                                   csv_facts, failed_row, fmt, fmt_counts, fmt_list, link_counters, outcome_of,
                                   read_json, tau_meas_excess)
from cosim.tools.soak_verdicts import (ERR_MARGIN_MM, FAULT_TO_STOP_MAX_S, S_MEAN_RATIO, SOURCES, TAU_MARGIN_MNM,
                                       TICK_TOL_MS, TRACKING_SCENARIOS, Check, checks_for, verdict)

__all__ = [
    "SOAK_JSON", "SOAK_MD", "SOAK_PNG", "MD_TABLES", "write_json", "markdown", "verdict_table", "plot",
    # re-exported: the rows
    "ROW_KEYS", "OUTCOMES", "VIOLATION_KEYS", "STEP_S", "LINK_COMPONENT", "CsvFacts", "read_json", "outcome_of",
    "csv_facts", "link_counters", "tau_meas_excess", "build_row", "failed_row",
    # re-exported: the verdicts
    "TRACKING_SCENARIOS", "S_MEAN_RATIO", "ERR_MARGIN_MM", "TAU_MARGIN_MNM", "FAULT_TO_STOP_MAX_S", "TICK_TOL_MS",
    "SOURCES", "Check", "checks_for", "verdict",
]

SOAK_JSON, SOAK_MD, SOAK_PNG = "soak.json", "soak.md", "soak.png"


def write_json(rows: Sequence[Mapping[str, Any]], out_dir: Path) -> Path:
    """soak.json (the list of rows), replaced atomically so a kill never leaves half a file."""
    path = Path(out_dir) / SOAK_JSON
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(list(rows), indent=2, allow_nan=False) + "\n")
    tmp.replace(path)
    return path


#: soak.md's tables: (title, [(column heading, row key)]); each table stays narrow enough to read.
MD_TABLES = (
    ("Motion and torque (each HIL value, then the plant FMU's of the same window; violations θ/θ̇/θ̈)", [
        ("scenario", "scenario"), ("outcome", "outcome"), ("err_max_mm x/y/z", "err_max_mm"),
        ("plant's", "err_plant_max_mm"), ("s_mean", "s_mean"), ("plant's", "s_plant_mean"),
        ("violations (commanded)", "violations"), ("meas_violations", "meas_violations"),
        ("plant's", "meas_violations_plant"), ("tau_meas_excess_max_mNm", "tau_meas_excess_max_mNm"),
        ("plant's", "tau_meas_excess_plant_mNm")]),
    ("Link", [
        ("scenario", "scenario"), ("tick_ms", "tick_ms"), ("missed_commands", "missed_commands"),
        ("stale_samples", "stale_samples"), ("interpolation_clamps", "interpolation_clamps"),
        ("restarts", "restarts"), ("resumed", "resumed"), ("lateness_ms_p99", "lateness_ms_p99"),
        ("auth_dropped", "auth_dropped"), ("forged_applied", "forged_applied"),
        ("fault_to_stop_s", "fault_to_stop_s")]),
    ("How each run ended", [("scenario", "scenario"), ("outcome", "outcome"), ("stop_reason", "stop_reason")]),
)


def _cell(v: Any) -> str:
    if isinstance(v, Mapping):
        v = fmt_counts(v)
    elif isinstance(v, list):
        v = fmt_list(v)
    else:
        v = fmt(v)
    return str(v).replace("|", "\\|").replace("\n", " ")


def markdown(rows: Sequence[Mapping[str, Any]], checks: Mapping[str, Sequence[Check]], *, header: str = "") -> str:
    """soak.md: the rows as three tables (motion and torque, link, how each run ended; missing
    values ``n/a``), then the verdict of every target."""
    lines = [header] if header else []
    for title, cols in MD_TABLES:
        lines += [f"### {title}", "", "| " + " | ".join(h for h, _ in cols) + " |", "|" + "---|" * len(cols)]
        lines += ["| " + " | ".join(_cell(r.get(k)) for _, k in cols) + " |" for r in rows]
        lines.append("")
    lines += ["### Verdicts", "", "| scenario | verdict | target | result | numbers |", "|---|---|---|---|---|"]
    for r in rows:
        cs = checks.get(r["scenario"], [])
        for c in cs:
            lines.append(f"| {r['scenario']} | {verdict(cs)} | {c.name} | {'ok' if c.passed else 'FAIL'} | "
                         f"{_cell(c.detail)} |")
    return "\n".join(lines) + "\n"


def verdict_table(rows: Sequence[Mapping[str, Any]], checks: Mapping[str, Sequence[Check]]) -> str:
    """A plain-text verdict table for the terminal: one line per scenario, failed targets named."""
    width = max([len(r["scenario"]) for r in rows] + [8])
    out = [f"{'scenario':<{width}}  verdict  outcome          failed targets"]
    for r in rows:
        cs = checks.get(r["scenario"], [])
        failed = "; ".join(f"{c.name} ({c.detail})" for c in cs if not c.passed) or "-"
        out.append(f"{r['scenario']:<{width}}  {verdict(cs):<7}  {str(r['outcome']):<15}  {failed}")
    return "\n".join(out)


_COLOUR = {"completed": "tab:green", "supervised_stop": "tab:orange", "failed": "tab:red"}


def plot(rows: Sequence[Mapping[str, Any]], path: Path) -> Path:
    """soak.png, per scenario, bars coloured by outcome (green completed, orange supervised stop,
    red failed), black lines the plant FMU's run of the same window: the max error per axis, s̄,
    the measured torque above its bound, and the measured θ/θ̇/θ̈ violations with the link's
    restarts / resumed / interpolation clamps written under them (n/a: not reported)."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    fig = Figure(figsize=(max(7.0, 1.0 * len(rows) + 2), 11.0), layout="constrained")
    ax_err, ax_s, ax_tau, ax_v = fig.subplots(4, 1)
    names = [r["scenario"] for r in rows]
    width = 0.26
    for i, r in enumerate(rows):
        colour = _COLOUR.get(r["outcome"], "tab:gray")
        err, plant = r.get("err_max_mm") or [None] * 3, r.get("err_plant_max_mm") or [None] * 3
        meas, meas_plant = r.get("meas_violations") or {}, r.get("meas_violations_plant") or {}
        for j in range(3):
            x = i + (j - 1) * width
            if err[j] is not None:
                ax_err.bar(x, err[j], width * 0.9, color=colour, alpha=0.55 + 0.15 * j)
            if plant[j] is not None:
                ax_err.plot([x - width * 0.45, x + width * 0.45], [plant[j]] * 2, color="black", lw=1.5)
            n = meas.get(VIOLATION_KEYS[j])
            if n is not None:
                ax_v.bar(x, n, width * 0.9, color=colour, alpha=0.55 + 0.15 * j)
            n = meas_plant.get(VIOLATION_KEYS[j])
            if n is not None:
                ax_v.plot([x - width * 0.45, x + width * 0.45], [n] * 2, color="black", lw=1.5)
        for ax, key, plant_key in ((ax_s, "s_mean", "s_plant_mean"),
                                   (ax_tau, "tau_meas_excess_max_mNm", "tau_meas_excess_plant_mNm")):
            if r.get(key) is not None:
                ax.bar(i, r[key], 0.6, color=colour)
            if r.get(plant_key) is not None:
                ax.plot([i - 0.35, i + 0.35], [r[plant_key]] * 2, color="black", lw=1.5)
    for ax in (ax_err, ax_s, ax_tau):
        ax.set_xticks(range(len(names)), names, rotation=30, ha="right", fontsize=8)
    # the link's counters under each scenario of the last panel (n/a: the run did not report them)
    ax_v.set_xticks(range(len(names)), [
        f"{r['scenario']}\nrestarts {fmt(r.get('restarts'))}\nresumed {fmt(r.get('resumed'))}\n"
        f"clamps {fmt(r.get('interpolation_clamps'))}" for r in rows], fontsize=6.5)
    for ax in (ax_err, ax_s, ax_tau, ax_v):
        ax.set_xlim(-0.6, len(names) - 0.4)
        ax.grid(axis="y", alpha=0.3)
    ax_err.set_ylabel("max tracking error, mm (x, y, z)")
    ax_err.set_title("HIL soak: bars = HIL run (per axis x/y/z, per kind θ/θ̇/θ̈), black lines = plant FMU, "
                     "same window")
    ax_s.set_ylabel("s̄ (mean path speed)")
    ax_tau.set_ylabel("measured |τ| above bound, mN·m")
    ax_v.set_ylabel("measured θ / θ̇ / θ̈ violations")
    counts = [n for r in rows for key in ("meas_violations", "meas_violations_plant")
              for n in (r.get(key) or {}).values() if n is not None]
    ax_v.set_ylim(0, max([1.0, *counts]) * 1.1)  # 0 violations everywhere: still a readable axis
    ax_v.yaxis.get_major_locator().set_params(integer=True)
    fig.legend(handles=[Patch(color=c, label=o) for o, c in _COLOUR.items()]
               + [Patch(color="black", label="plant FMU")], loc="outside lower center", ncols=4, fontsize=8)
    fig.savefig(path, dpi=110)
    return Path(path)
