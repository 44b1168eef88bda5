"""The HIL soak's results: one row per scenario from the files its runs left, verdicts, soak.json/.md/.png.

Pure file reading and arithmetic (no processes): :mod:`cosim.tools.hil_soak` runs the scenarios and
calls :func:`build_row` after each one, so every number here can be tested from synthetic files.

A row (keys exactly as issue 11 lists them, :data:`ROW_KEYS`):

- ``scenario``; ``outcome``: ``completed`` / ``supervised_stop`` / ``failed`` (from run.json's
  status; no run.json or an orchestration error: failed); ``stop_reason``: run.json's
  ``stop_reason`` (completed), the supervisor's reason (supervised stop) or the error (failed);
- ``err_max_mm`` [x, y, z], ``s_mean``, ``violations`` {theta, theta_dot, theta_ddot} (commanded,
  must be 0) and ``tau_excess_max_mNm``: the HIL run's summary.json (:mod:`cosim.paper.tracking_report`);
  ``err_plant_max_mm`` and ``s_plant_mean``: the plant-FMU run of the same window;
- ``missed_commands`` and ``forged_applied`` (= ``foreign_applied``): the emulator's summary JSON;
- ``stale_samples``: the adapter's last ``plant.stale_samples`` in trajectory.csv;
- ``lateness_ms_p99``: run.json ``realtime.lateness_ms_p99``;
- ``auth_dropped``: the emulator's ``auth_dropped`` + the adapter's last ``plant.auth_dropped``;
- ``fault_to_stop_s``: first CSV time with ``controller.fault`` != 0 minus the emulator's
  ``stall_injected_applied_step`` · 0.01 s (None unless both exist).

A value whose source is missing is None, and a verdict that needs it fails: missing evidence is
never a pass.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

from cosim.paper.tracking_report import ReportError, read_trajectory

log = logging.getLogger(__name__)

ROW_KEYS = ("scenario", "outcome", "stop_reason", "err_max_mm", "err_plant_max_mm", "s_mean", "s_plant_mean",
            "violations", "tau_excess_max_mNm", "missed_commands", "stale_samples", "lateness_ms_p99",
            "auth_dropped", "forged_applied", "fault_to_stop_s")
OUTCOMES = ("completed", "supervised_stop", "failed")
VIOLATION_KEYS = ("theta", "theta_dot", "theta_ddot")
STEP_S = 0.01
#: Targets (issue 11). Scenarios that must complete like the plant FMU does:
TRACKING_SCENARIOS = ("clean", "loss10", "burst", "delay", "stall", "cpu")
S_MEAN_RATIO = 0.9  # s_mean >= 0.9 * s_plant_mean
ERR_MARGIN_MM = 0.1  # each axis err_max_mm <= err_plant_max_mm + 0.1
FAULT_TO_STOP_MAX_S = 0.25  # severe: the supervisor trips within 0.25 s of the injected stall
SOAK_JSON, SOAK_MD, SOAK_PNG = "soak.json", "soak.md", "soak.png"


def read_json(path: Path) -> dict[str, Any] | None:
    """The JSON object in ``path``, or None when missing or unreadable (logged)."""
    try:
        doc = json.loads(Path(path).read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        log.warning("%s: unreadable (%s)", path, exc)
        return None
    return doc if isinstance(doc, dict) else None


def _int(x: Any) -> int | None:
    return int(x) if isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) else None


def _float(x: Any) -> float | None:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) else None


def outcome_of(run: Mapping[str, Any] | None) -> tuple[str, str | None]:
    """(outcome, stop_reason) from a run.json document (None: no run.json)."""
    if run is None:
        return "failed", "no run.json: the run did not start"
    status = str(run.get("status", ""))
    if status == "completed":
        return "completed", run.get("stop_reason")
    if status.startswith("failed: supervised stop:"):
        stop = run.get("supervised_stop") or {}
        return "supervised_stop", stop.get("reason") or status.removeprefix("failed: supervised stop:").strip()
    if status == "running":
        return "failed", "run.json still says running: the master was killed"
    return "failed", run.get("error") or status or "run.json has no status"


@dataclass(frozen=True, kw_only=True)
class CsvFacts:
    """What the soak needs from a trajectory.csv: final adapter counters, first fault time."""

    stale_samples: int | None
    auth_dropped: int | None
    first_fault_s: float | None


def csv_facts(path: Path) -> CsvFacts:
    """Read ``plant.stale_samples``, ``plant.auth_dropped`` (last row) and the first ``controller.fault`` != 0."""
    try:
        traj = read_trajectory(path)
    except ReportError as exc:  # a run that never started has none: its row says so already
        log.info("soak: %s", exc)
        return CsvFacts(stale_samples=None, auth_dropped=None, first_fault_s=None)

    def last(name: str) -> int | None:
        col = traj.get(name)
        return _int(col[-1]) if col is not None and col.size else None

    fault = traj.get("controller.fault")
    first = None
    if fault is not None:
        hits = (fault != 0).nonzero()[0]
        first = float(traj.time_s[hits[0]]) if hits.size else None
    return CsvFacts(stale_samples=last("plant.stale_samples"), auth_dropped=last("plant.auth_dropped"),
                    first_fault_s=first)


def build_row(scenario: str, *, run_dir: Path, emulator_json: Path, plant_summary: Mapping[str, Any] | None,
              error: str | None = None) -> dict[str, Any]:
    """The soak row of one scenario (see the module docstring).

    Args:
        scenario: the scenario's name.
        run_dir: the master's output folder (run.json, summary.json, trajectory.csv).
        emulator_json: the emulator's ``--summary-json`` file.
        plant_summary: summary.json of the plant-FMU run of the same window (None: it failed).
        error: an orchestration error (a child that would not start, a timeout): outcome failed.
    """
    run = read_json(run_dir / "run.json")
    summary = read_json(run_dir / "summary.json") or {}
    emu = read_json(emulator_json) or {}
    outcome, reason = outcome_of(run)
    if error is not None:  # the orchestration's error first, what the files say after it
        reason = f"{error}; {reason}" if outcome == "failed" and reason else error
        outcome = "failed"
    facts = csv_facts(run_dir / "trajectory.csv")
    violations = summary.get("violations") or {}
    plant = plant_summary or {}
    emu_auth, csv_auth = _int(emu.get("auth_dropped")), facts.auth_dropped
    applied_step = _int(emu.get("stall_injected_applied_step"))
    fault_to_stop = (round(facts.first_fault_s - applied_step * STEP_S, 6)
                     if facts.first_fault_s is not None and applied_step is not None else None)
    realtime = (run or {}).get("realtime") or {}
    row = {
        "scenario": scenario,
        "outcome": outcome,
        "stop_reason": reason,
        "err_max_mm": summary.get("err_max_mm"),
        "err_plant_max_mm": plant.get("err_max_mm"),
        "s_mean": _float(summary.get("s_mean")),
        "s_plant_mean": _float(plant.get("s_mean")),
        "violations": {k: _int(violations.get(k)) for k in VIOLATION_KEYS},
        "tau_excess_max_mNm": _float(violations.get("tau_excess_max_mNm")),
        "missed_commands": _int(emu.get("missed_commands")),
        "stale_samples": facts.stale_samples,
        "lateness_ms_p99": _float(realtime.get("lateness_ms_p99")),
        "auth_dropped": emu_auth + csv_auth if emu_auth is not None and csv_auth is not None else None,
        "forged_applied": _int(emu.get("foreign_applied")),
        "fault_to_stop_s": fault_to_stop,
    }
    assert tuple(row) == ROW_KEYS
    return row


def failed_row(scenario: str, error: str) -> dict[str, Any]:
    """A row for a scenario that produced nothing to read."""
    row = {k: None for k in ROW_KEYS}
    row.update(scenario=scenario, outcome="failed", stop_reason=error,
               violations={k: None for k in VIOLATION_KEYS})
    return row


# --- verdicts ------------------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class Check:
    """One target of one scenario: what, whether it holds, the numbers behind it."""

    name: str
    passed: bool
    detail: str


def _zero_violations(row: Mapping[str, Any]) -> Check:
    v = row.get("violations") or {}
    counts = [v.get(k) for k in VIOLATION_KEYS]
    return Check(name="0 violations", passed=all(c == 0 for c in counts),
                 detail=", ".join(f"{k} {v.get(k)}" for k in VIOLATION_KEYS))


def checks_for(row: Mapping[str, Any], *, forged_sent: int | None = None, v1_sent: int | None = None,
               v1_counted: int | None = None) -> list[Check]:
    """The targets of ``row``'s scenario (issue 11); an unknown scenario has none.

    Forgery: ``forged_sent`` = the attacker's authenticated-looking datagrams (replays, flipped
    byte, bumped sequence number) and ``v1_sent`` its version-1 datagrams (no tag at all): the
    robot must drop every one of them as ``auth_dropped``; the v1 ones are also counted apart
    (``v1_datagrams`` = ``v1_counted``, for the one clear log line).
    """
    sc = row["scenario"]
    out: list[Check] = []
    if sc in TRACKING_SCENARIOS:
        out.append(Check(name="completed", passed=row["outcome"] == "completed", detail=str(row["outcome"])))
        out.append(_zero_violations(row))
        s, sp = row.get("s_mean"), row.get("s_plant_mean")
        out.append(Check(name=f"s_mean >= {S_MEAN_RATIO}·plant", passed=s is not None and sp is not None
                         and s >= S_MEAN_RATIO * sp, detail=f"{_fmt(s)} vs {_fmt(sp)}"))
        e, ep = row.get("err_max_mm"), row.get("err_plant_max_mm")
        ok = (isinstance(e, list) and isinstance(ep, list) and len(e) == len(ep) == 3
              and all(a is not None and b is not None and a <= b + ERR_MARGIN_MM for a, b in zip(e, ep)))
        out.append(Check(name=f"err_max <= plant + {ERR_MARGIN_MM} mm", passed=ok,
                         detail=f"{_fmt_list(e)} mm vs the plant's {_fmt_list(ep)} mm"))
    elif sc == "severe":
        out.append(Check(name="supervised stop", passed=row["outcome"] == "supervised_stop",
                         detail=str(row["outcome"])))
        f = row.get("fault_to_stop_s")
        out.append(Check(name=f"fault_to_stop <= {FAULT_TO_STOP_MAX_S} s",
                         passed=f is not None and f <= FAULT_TO_STOP_MAX_S, detail=f"{_fmt(f)} s"))
        out.append(_zero_violations(row))
    elif sc == "forgery":
        fa = row.get("forged_applied")
        out.append(Check(name="forged_applied = 0", passed=fa == 0, detail=str(fa)))
        ad = row.get("auth_dropped")
        # every forged datagram is counted as auth_dropped, the unauthenticated v1 ones included
        every = None if forged_sent is None else forged_sent + (v1_sent or 0)
        out.append(Check(name="auth_dropped >= forged sent", passed=ad is not None and every is not None
                         and ad >= every, detail=f"{ad} vs {every} sent"))
        if v1_sent is not None:
            out.append(Check(name="v1 datagrams all dropped", passed=v1_counted is not None and v1_counted >= v1_sent,
                             detail=f"{v1_counted} counted vs {v1_sent} sent"))
    return out


def verdict(checks: Sequence[Check]) -> str:
    return "pass" if checks and all(c.passed for c in checks) else "FAIL"


def _fmt(x: Any) -> str:
    return "—" if x is None else (f"{x:.3g}" if isinstance(x, float) else str(x))


def _fmt_list(xs: Any) -> str:
    """x / y / z values as a reader writes them."""
    return " / ".join(_fmt(x) for x in xs) if isinstance(xs, list) else "—"


# --- outputs -------------------------------------------------------------------------------------

def write_json(rows: Sequence[Mapping[str, Any]], out_dir: Path) -> Path:
    """soak.json (the list of rows), replaced atomically so a kill never leaves half a file."""
    path = Path(out_dir) / SOAK_JSON
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(list(rows), indent=2, allow_nan=False) + "\n")
    tmp.replace(path)
    return path


def markdown(rows: Sequence[Mapping[str, Any]], checks: Mapping[str, Sequence[Check]], *, header: str = "") -> str:
    """soak.md: the rows as a table, then the verdict of every target."""
    cols = ["scenario", "outcome", "err_max_mm", "err_plant_max_mm", "s_mean", "s_plant_mean", "violations",
            "tau_excess_max_mNm", "missed_commands", "stale_samples", "lateness_ms_p99", "auth_dropped",
            "forged_applied", "fault_to_stop_s", "stop_reason"]
    lines = [header] if header else []
    lines += ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        cells = []
        for c in cols:
            v = r.get(c)
            if c == "violations":
                v = "/".join(_fmt((v or {}).get(k)) for k in VIOLATION_KEYS)
            elif isinstance(v, list):
                v = _fmt_list(v)
            else:
                v = _fmt(v)
            cells.append(str(v).replace("|", "\\|").replace("\n", " "))
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "| scenario | verdict | target | result | numbers |", "|---|---|---|---|---|"]
    for r in rows:
        cs = checks.get(r["scenario"], [])
        for c in cs:
            lines.append(f"| {r['scenario']} | {verdict(cs)} | {c.name} | {'ok' if c.passed else 'FAIL'} | {c.detail} |")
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
    """soak.png: per scenario the max error per axis against the plant FMU's, and s̄ against the
    plant's; bars coloured by outcome (green completed, orange supervised stop, red failed)."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    fig = Figure(figsize=(max(6.0, 1.3 * len(rows) + 2), 6.5), layout="constrained")
    ax_err, ax_s = fig.subplots(2, 1)
    names = [r["scenario"] for r in rows]
    width = 0.26
    for i, r in enumerate(rows):
        colour = _COLOUR.get(r["outcome"], "tab:gray")
        err, plant = r.get("err_max_mm") or [None] * 3, r.get("err_plant_max_mm") or [None] * 3
        for j in range(3):
            x = i + (j - 1) * width
            if err[j] is not None:
                ax_err.bar(x, err[j], width * 0.9, color=colour, alpha=0.55 + 0.15 * j)
            if plant[j] is not None:
                ax_err.plot([x - width * 0.45, x + width * 0.45], [plant[j]] * 2, color="black", lw=1.5)
        if r.get("s_mean") is not None:
            ax_s.bar(i, r["s_mean"], 0.6, color=colour)
        if r.get("s_plant_mean") is not None:
            ax_s.plot([i - 0.35, i + 0.35], [r["s_plant_mean"]] * 2, color="black", lw=1.5)
    for ax in (ax_err, ax_s):
        ax.set_xticks(range(len(names)), names)
        ax.grid(axis="y", alpha=0.3)
    ax_err.set_ylabel("max tracking error, mm (x, y, z)")
    ax_err.set_title("HIL soak: bars = HIL run per axis x/y/z, black lines = plant FMU, same window")
    ax_s.set_ylabel("s̄ (mean path speed)")
    ax_s.legend(handles=[Patch(color=c, label=o) for o, c in _COLOUR.items()]
                + [Patch(color="black", label="plant FMU")], loc="upper right", fontsize=8)
    fig.savefig(path, dpi=110)
    return Path(path)
