"""Table II's rows as files and text: the CSV, the Markdown table, the console table and the plot.

The rows are those of :mod:`cosim.paper.table2` (one dict per test, keys :data:`TABLE2_COLUMNS`,
a missing value None). The Markdown table has every column, ours next to the paper's; the
console table (:func:`table2_console`) keeps what a reader compares at a glance within
:data:`CONSOLE_WIDTH` columns and lists why a test failed below it.
"""

from __future__ import annotations

import csv
import math
import textwrap
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from cosim.paper.scenarios import PaperTest, paper_table2

#: The paper's columns (paper_table2.csv), then our safety columns and the run's status.
PAPER_COLUMNS = ("test", "T_s", "T_act_s", "tau_bound_mNm", "vel_bound_rad_s", "acc_bound_rad_s2",
                 "err_x_max_mm", "err_y_max_mm", "err_z_max_mm", "tau_abs_max_mNm", "s_ref", "s_mean",
                 "lin_err_max_mNm")
TABLE2_COLUMNS = PAPER_COLUMNS + ("viol_theta", "viol_theta_dot", "viol_theta_ddot", "tau_excess_max_mNm",
                                  "tau_model_abs_max_mNm", "tau_model_settled_max_mNm", "T_min_s", "T_min_free_s",
                                  "status")
#: The console table's width, characters: a terminal of 100 columns shows it unwrapped.
CONSOLE_WIDTH = 100
_ERR_KEYS = ("err_x_max_mm", "err_y_max_mm", "err_z_max_mm")
_VIOL_KEYS = ("viol_theta", "viol_theta_dot", "viol_theta_ddot")


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v)


def write_table2_csv(rows: Sequence[Mapping[str, Any]], path: Path) -> Path:
    """``path`` with header :data:`TABLE2_COLUMNS`; missing values are empty cells."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(TABLE2_COLUMNS)
        for r in rows:
            w.writerow([_cell(r.get(c)) for c in TABLE2_COLUMNS])
    return path


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)


def _mm(v: Any) -> str:
    """A length in mm to 2 decimals (0.01 mm: well below what the table compares)."""
    return f"{v:.2f}" if isinstance(v, (int, float)) and math.isfinite(v) else "–"


def _paper_by_test(paper: Sequence[PaperTest] | None) -> dict[int, PaperTest]:
    return {p.test: p for p in (paper if paper is not None else paper_table2())}


def table2_markdown(rows: Sequence[Mapping[str, Any]], paper: Sequence[PaperTest] | None = None) -> str:
    """A Markdown table: each result as ``ours / paper``, then our violation counts and status."""
    by_test = _paper_by_test(paper)
    head = ["test", "T (s)", "T_act (s)", "τ_M (mN·m)", "θ̇_M (rad/s)", "θ̈_M (rad/s²)", "|ε_x| (mm)",
            "|ε_y| (mm)", "|ε_z| (mm)", "|τ|max (mN·m)", "s_ref", "s̄", "|ε_lin| (mN·m)",
            "viol θ/θ̇/θ̈", "τ excess (mN·m)", "|Γ̃|max planned (mN·m)", "from 0.1 s", "T_min (s)", "T_min free (s)",
            "status"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        p = by_test.get(r["test"])

        def both(key: str) -> str:
            theirs = getattr(p, key) if p is not None else None
            return f"{_fmt(r.get(key))} / {_fmt(theirs)}"

        viol = "/".join(_fmt(r.get(k)) for k in _VIOL_KEYS)
        lines.append("| " + " | ".join([
            str(r["test"]), _fmt(r.get("T_s")), both("T_act_s"), _fmt(r.get("tau_bound_mNm")),
            _fmt(r.get("vel_bound_rad_s")), _fmt(r.get("acc_bound_rad_s2")), both("err_x_max_mm"),
            both("err_y_max_mm"), both("err_z_max_mm"), both("tau_abs_max_mNm"), _fmt(r.get("s_ref")),
            both("s_mean"), both("lin_err_max_mNm"), viol, _fmt(r.get("tau_excess_max_mNm")),
            _fmt(r.get("tau_model_abs_max_mNm")), _fmt(r.get("tau_model_settled_max_mNm")), _fmt(r.get("T_min_s")),
            _fmt(r.get("T_min_free_s")),
            str(r["status"]).replace("|", "/")]) + " |")
    note = ("Each result cell is *ours / the paper's*. Errors: nominal P(θ) of the measured motor "
            "positions vs P_d(ξ); viol: steps whose planned θ, θ̇, θ̈ break a hard bound (must be 0). "
            "|τ|max and τ excess are measured (model error and sensor noise included); |Γ̃|max planned is "
            "the linearized network torque the controller held (from 0.1 s: once the robot has left its start "
            "state). T_min: the least time the robot needs for the "
            "path inside the test's velocity and acceleration bounds, along the posture the controller holds; "
            "T_min free: the same over every joint path that keeps the nominal tip on the path (the motors' "
            "redundancy used; a local optimum).")
    return "\n".join(lines) + "\n\n" + note + "\n"


def _console_cells(r: Mapping[str, Any], p: PaperTest | None) -> list[str]:
    """One console row: test, T_act, our and the paper's errors, |τ|max, s̄, violations, status."""
    def both(key: str, digits: int = 3) -> str:
        return f"{_fmt(r.get(key), digits)} / {_fmt(getattr(p, key) if p is not None else None, digits)}"

    status = str(r["status"])
    return [str(r["test"]), both("T_act_s"),
            "/".join(_mm(r.get(k)) for k in _ERR_KEYS),
            "/".join(_fmt(getattr(p, k), 2) for k in _ERR_KEYS) if p is not None else "–",
            both("tau_abs_max_mNm"), both("s_mean"), "/".join(_fmt(r.get(k)) for k in _VIOL_KEYS),
            status.split(":", 1)[0]]


def table2_console(rows: Sequence[Mapping[str, Any]], paper: Sequence[PaperTest] | None = None,
                   *, details: str = "table2.md") -> str:
    """Table II for a terminal, no line longer than :data:`CONSOLE_WIDTH`: per test T_act, the
    largest error per axis (ours, then the paper's), |τ|max, s̄ (``ours / paper's``), the hard-bound
    violations and the status word; then, wrapped, why each test that did not complete did not.
    ``details`` names where every column is (the Markdown file: the set-up, |ε_lin|, ...)."""
    by_test = _paper_by_test(paper)
    head = ["test", "T_act (s)", "|ε| x/y/z (mm)", "paper's", "|τ|max (mN·m)", "s mean", "viol", "status"]
    body = [_console_cells(r, by_test.get(r["test"])) for r in rows]
    widths = [max(len(line[i]) for line in [head] + body) for i in range(len(head))]

    def line(cells: Sequence[str]) -> str:
        text = "  ".join(c.rjust(w) for c, w in zip(cells[:-1], widths))
        room = max(CONSOLE_WIDTH - len(text) - 2, 1)  # the status word takes what is left
        status = cells[-1] if len(cells[-1]) <= room else cells[-1][:room - 1] + "…"
        return f"{text}  {status}"

    out = [line(head)] + [line(cells) for cells in body]
    notes = [f"test {r['test']}: {r['status']}" for r in rows if r["status"] != "completed"]
    legend = (f"Cells 'a / b': ours / the paper's. viol: steps whose planned θ, θ', θ'' break a hard "
              f"bound (must be 0/0/0). Every column: {details}.")
    for text in [legend] + notes:
        out += textwrap.wrap(text, CONSOLE_WIDTH, subsequent_indent="  ", break_long_words=True)
    return "\n".join(out) + "\n"


def has_results(rows: Sequence[Mapping[str, Any]]) -> bool:
    """True when some row holds a result of ours (a test that ran), not only the set-up."""
    return any(r.get(k) is not None for r in rows for k in ("T_act_s", "s_mean") + _ERR_KEYS)


def plot_table2(rows: Sequence[Mapping[str, Any]], path: Path, paper: Sequence[PaperTest] | None = None) -> Path:
    """Per-test bars, ours vs the paper: max |error| over x/y/z, s_mean, T_act/T and |τ|max/τ_M (with
    the bound, 1.0, drawn); one legend for the figure, outside the panels."""
    from matplotlib.figure import Figure

    by_test = _paper_by_test(paper)
    tests = [r["test"] for r in rows]
    nan = float("nan")

    def ours(r: Mapping[str, Any], f: Callable[[Mapping[str, Any]], Any]) -> float:
        try:
            v = f(r)
        except TypeError:  # a missing value in a failed row
            return nan
        return nan if v is None else float(v)

    panels = (
        ("max |position error| (mm)", lambda r: max(r["err_x_max_mm"], r["err_y_max_mm"], r["err_z_max_mm"]),
         lambda p: max(p.err_x_max_mm, p.err_y_max_mm, p.err_z_max_mm)),
        ("mean path-speed scaling s̄", lambda r: r["s_mean"], lambda p: p.s_mean),
        ("T_act / T", lambda r: r["T_act_s"] / r["T_s"], lambda p: p.T_act_s / p.T_s),
        ("|τ|max / τ_M", lambda r: r["tau_abs_max_mNm"] / r["tau_bound_mNm"], lambda p: p.tau_abs_max_mNm / p.tau_bound_mNm),
    )
    fig = Figure(figsize=(12, 7), layout="constrained")
    axes = fig.subplots(2, 2).flat
    x = list(range(len(tests)))
    for ax, (label, f_ours, f_paper) in zip(axes, panels):
        a = [ours(r, f_ours) for r in rows]
        b = [f_paper(by_test[t]) if t in by_test else nan for t in tests]
        ax.bar([i - 0.2 for i in x], a, width=0.4, color="tab:blue", label="this implementation")
        ax.bar([i + 0.2 for i in x], b, width=0.4, color="tab:orange", label="paper")
        for i, r in enumerate(rows):
            if str(r["status"]).startswith("failed"):
                ax.text(i - 0.2, 0.0, "failed", rotation=90, ha="center", va="bottom", fontsize=8, color="red")
        ax.set_xticks(x, [f"test {t}" for t in tests])
        ax.set_title(label)
    axes[3].axhline(1.0, color="k", linestyle="--", linewidth=0.9, label="bound τ_M")
    handles, labels = axes[3].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=len(labels), fontsize=9)
    fig.suptitle("Table II: closed-loop tests, this implementation vs the paper")
    path = Path(path)
    fig.savefig(path, dpi=90)
    return path
