"""The HIL soak's results: one row per scenario from the files its runs left, verdicts, soak.json/.md/.png.

Pure file reading and arithmetic (no processes): :mod:`cosim.tools.hil_soak` runs the scenarios and
calls :func:`build_row` after each one, so every number here can be tested from synthetic files.

A row (keys :data:`ROW_KEYS`):

- ``scenario``; ``outcome``: ``completed`` / ``supervised_stop`` / ``failed`` (from run.json's
  status; no run.json or an orchestration error: failed); ``stop_reason``: run.json's
  ``stop_reason`` (completed), the supervisor's reason (supervised stop) or the error (failed);
- from the HIL run's summary.json (:mod:`cosim.paper.tracking_report`): ``err_max_mm`` [x, y, z],
  ``s_mean``, ``violations`` {theta, theta_dot, theta_ddot} (commanded, hard bounds),
  ``meas_violations`` {theta, theta_dot, theta_ddot} (the measured motion: summary.json
  ``violations_measured``), ``tau_excess_max_mNm`` (the report's ``violations.tau_excess_max_mNm``)
  and ``tau_meas_excess_max_mNm`` = max(``tau_abs_max_mNm`` − ``bounds.tau_max_mnm``, 0): the
  largest measured torque above its bound (the same quantity, taken from the measured-torque field
  and the bound the run was judged against);
- the same of the plant-FMU run of the same window: ``err_plant_max_mm``, ``s_plant_mean``,
  ``meas_violations_plant``, ``tau_meas_excess_plant_mNm``;
- ``missed_commands`` and ``forged_applied`` (= ``foreign_applied``): the emulator's summary JSON;
- ``stale_samples``: the adapter's last ``plant.stale_samples`` in trajectory.csv;
- ``lateness_ms_p99``: run.json ``realtime.lateness_ms_p99``;
- ``auth_dropped``: the emulator's ``auth_dropped`` + the adapter's last ``plant.auth_dropped``;
- ``fault_to_stop_s``: first CSV time with ``controller.fault`` != 0 minus the emulator's
  ``stall_injected_applied_step`` · 0.01 s (None unless both exist);
- from run.json's ``"link"`` object (the adapter's final ``link_counters``, copied by the master):
  ``restarts``, ``resumed``; ``interpolation_clamps`` = its ``interp_clamps``, else the emulator
  summary's; ``tick_ms`` = the driver tick the adapter was told (its ``tick_ms``), else the
  emulator summary's (the tick it was started with); ``tick_ms_source``: ``link``, ``emulator``
  or None, which of the two.

A value whose source is missing is None (shown as ``n/a``), and a verdict that needs it fails with
a message naming what was missing: missing evidence is never a pass.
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
            "violations", "meas_violations", "meas_violations_plant", "tau_excess_max_mNm",
            "tau_meas_excess_max_mNm", "tau_meas_excess_plant_mNm", "missed_commands", "stale_samples",
            "lateness_ms_p99", "auth_dropped", "forged_applied", "fault_to_stop_s", "tick_ms",
            "tick_ms_source", "interpolation_clamps", "restarts", "resumed")
OUTCOMES = ("completed", "supervised_stop", "failed")
VIOLATION_KEYS = ("theta", "theta_dot", "theta_ddot")
STEP_S = 0.01
#: Targets. Scenarios whose faults a robot link must tolerate: they complete like the plant FMU does.
TRACKING_SCENARIOS = ("clean", "loss10", "burst", "delay", "stall", "cpu", "delay_stall", "loss_delay_stall",
                      "jitter_stall", "reorder_dup", "restart", "tick_1ms", "tick_2ms", "tick_4ms", "tick_8ms")
S_MEAN_RATIO = 0.9  # s_mean >= 0.9 * s_plant_mean
ERR_MARGIN_MM = 0.1  # each axis err_max_mm <= err_plant_max_mm + 0.1
TAU_MARGIN_MNM = 0.05  # tau_meas_excess_max_mNm <= tau_meas_excess_plant_mNm + 0.05
FAULT_TO_STOP_MAX_S = 0.25  # severe: the supervisor trips within 0.25 s of the injected stall
TICK_TOL_MS = 1e-6  # the driver tick the adapter reports (from tick_ns) against the one asked for
SOAK_JSON, SOAK_MD, SOAK_PNG = "soak.json", "soak.md", "soak.png"
#: Where each judged value comes from: what a failed check says when the value is missing.
SOURCES = {
    "outcome": "run.json status",
    "err_max_mm": "the run's summary.json err_max_mm",
    "err_plant_max_mm": "the plant reference's summary.json err_max_mm",
    "s_mean": "the run's summary.json s_mean",
    "s_plant_mean": "the plant reference's summary.json s_mean",
    "violations": "the run's summary.json violations",
    "meas_violations": "the run's summary.json violations_measured",
    "tau_meas_excess_max_mNm": "the run's summary.json tau_abs_max_mNm and bounds.tau_max_mnm",
    "tau_meas_excess_plant_mNm": "the plant reference's summary.json tau_abs_max_mNm and bounds.tau_max_mnm",
    "fault_to_stop_s": "trajectory.csv controller.fault and the emulator's stall_injected_applied_step",
    "forged_applied": "the emulator summary's foreign_applied",
    "auth_dropped": "the emulator summary's and trajectory.csv's auth_dropped",
    "tick_ms": "run.json link.tick_ms or the emulator summary's tick_ms",
    "restarts": "run.json link.restarts",
    "resumed": "run.json link.resumed",
}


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


#: The component of test 2's HIL system whose ``link_counters`` the soak reads (the adapter).
LINK_COMPONENT = "plant"


def link_counters(run: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """run.json's ``"link"`` object (the adapter's final ``link_counters``, copied by the master),
    or None when the run has none (a master or adapter that does not write it) or an unreadable
    one (``{"error", "raw"}``). Read defensively: a JSON text is parsed; the ``{component:
    counters}`` form (several components with counters) gives the adapter's
    (:data:`LINK_COMPONENT`, else the only one)."""
    link = (run or {}).get("link")
    if isinstance(link, str):  # the String output as the adapter gives it, not parsed by the master
        try:
            link = json.loads(link)
        except ValueError:
            log.warning("run.json link: not a JSON object: %.80r", link)
            return None
    if not isinstance(link, dict) or ("error" in link and "raw" in link):
        return None
    if link and all(isinstance(v, dict) for v in link.values()) and "dropped" not in link:
        nested = link.get(LINK_COMPONENT, next(iter(link.values())) if len(link) == 1 else None)
        return link_counters({"link": nested}) if nested is not None else None
    return link


def tau_meas_excess(summary: Mapping[str, Any] | None) -> float | None:
    """The largest measured |torque| above its bound, mN·m (>= 0), from a summary.json document:
    ``tau_abs_max_mNm`` − ``bounds.tau_max_mnm``; None when either is missing."""
    s = summary or {}
    tau, bound = _float(s.get("tau_abs_max_mNm")), _float((s.get("bounds") or {}).get("tau_max_mnm"))
    return None if tau is None or bound is None else max(tau - bound, 0.0)


def _counts(doc: Any) -> dict[str, int | None]:
    """{theta, theta_dot, theta_ddot} counts of a violations record (None for each one missing)."""
    d = doc if isinstance(doc, Mapping) else {}
    return {k: _int(d.get(k)) for k in VIOLATION_KEYS}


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
    link = link_counters(run) or {}
    emu_other = emu.get("other") if isinstance(emu.get("other"), Mapping) else {}

    def link_or_emulator(key: str, conv: Any) -> tuple[Any, str | None]:
        """(value, "link" | "emulator") of the first source that has ``key``; (None, None)."""
        for source, value in (("link", link.get(key)), ("emulator", emu.get(key)), ("emulator", emu_other.get(key))):
            if conv(value) is not None:
                return conv(value), source
        return None, None

    tick_ms, tick_source = link_or_emulator("tick_ms", _float)

    row = {
        "scenario": scenario,
        "outcome": outcome,
        "stop_reason": reason,
        "err_max_mm": summary.get("err_max_mm"),
        "err_plant_max_mm": plant.get("err_max_mm"),
        "s_mean": _float(summary.get("s_mean")),
        "s_plant_mean": _float(plant.get("s_mean")),
        "violations": _counts(violations),
        "meas_violations": _counts(summary.get("violations_measured")),
        "meas_violations_plant": _counts(plant.get("violations_measured")),
        "tau_excess_max_mNm": _float(violations.get("tau_excess_max_mNm")),
        "tau_meas_excess_max_mNm": tau_meas_excess(summary),
        "tau_meas_excess_plant_mNm": tau_meas_excess(plant),
        "missed_commands": _int(emu.get("missed_commands")),
        "stale_samples": facts.stale_samples,
        "lateness_ms_p99": _float(realtime.get("lateness_ms_p99")),
        "auth_dropped": emu_auth + csv_auth if emu_auth is not None and csv_auth is not None else None,
        "forged_applied": _int(emu.get("foreign_applied")),
        "fault_to_stop_s": fault_to_stop,
        "tick_ms": tick_ms,
        "tick_ms_source": tick_source,
        "interpolation_clamps": link_or_emulator("interp_clamps", _int)[0],
        "restarts": _int(link.get("restarts")),
        "resumed": _int(link.get("resumed")),
    }
    assert tuple(row) == ROW_KEYS
    return row


def failed_row(scenario: str, error: str) -> dict[str, Any]:
    """A row for a scenario that produced nothing to read."""
    row: dict[str, Any] = {k: None for k in ROW_KEYS}
    row.update(scenario=scenario, outcome="failed", stop_reason=error)
    for key in ("violations", "meas_violations", "meas_violations_plant"):
        row[key] = {k: None for k in VIOLATION_KEYS}
    return row


# --- verdicts ------------------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class Check:
    """One target of one scenario: what, whether it holds, the numbers behind it."""

    name: str
    passed: bool
    detail: str


def _missing(*what: str) -> str:
    """The detail of a check that could not be evaluated: which values, from where."""
    return "missing: " + "; ".join(f"{w} ({SOURCES[w]})" if w in SOURCES else w for w in what)


def _judged(name: str, row: Mapping[str, Any], keys: Sequence[str], test: Any, detail: Any) -> Check:
    """A check of ``row[keys]``: failed with a "missing: ..." detail when one is None, else
    ``test(*values)`` with ``detail(*values)``."""
    values = [row.get(k) for k in keys]
    absent = [k for k, v in zip(keys, values) if v is None]
    if absent:
        return Check(name=name, passed=False, detail=_missing(*absent))
    return Check(name=name, passed=bool(test(*values)), detail=detail(*values))


def _zero(row: Mapping[str, Any], key: str, what: str) -> Check:
    """0 violations of every kind in ``row[key]``; a kind without a count fails, named."""
    v = row.get(key) or {}
    absent = [k for k in VIOLATION_KEYS if v.get(k) is None]
    name = f"0 {what} violations"
    counts = ", ".join(f"{k} {_fmt(v.get(k))}" for k in VIOLATION_KEYS)
    if absent:
        return Check(name=name, passed=False, detail=f"missing: {', '.join(absent)} ({SOURCES[key]}); {counts}")
    return Check(name=name, passed=all(v[k] == 0 for k in VIOLATION_KEYS), detail=counts)


def _err_check(row: Mapping[str, Any]) -> Check:
    name = f"err_max <= plant + {ERR_MARGIN_MM} mm"
    e, ep = row.get("err_max_mm"), row.get("err_plant_max_mm")
    bad = [k for k, v in (("err_max_mm", e), ("err_plant_max_mm", ep))
           if not (isinstance(v, list) and len(v) == 3 and all(_float(a) is not None for a in v))]
    if bad:
        return Check(name=name, passed=False, detail=_missing(*bad) + f" (got {_fmt_list(e)} vs {_fmt_list(ep)})")
    return Check(name=name, passed=all(a <= b + ERR_MARGIN_MM for a, b in zip(e, ep)),
                 detail=f"{_fmt_list(e)} mm vs the plant's {_fmt_list(ep)} mm")


def _tracking_checks(row: Mapping[str, Any]) -> list[Check]:
    """What a tolerable fault must leave as the plant FMU does: completed, the hard bounds held as
    commanded and as measured, the path speed, the errors and the measured torque near the plant's."""
    return [
        Check(name="completed", passed=row["outcome"] == "completed", detail=str(row["outcome"])),
        _zero(row, "violations", "commanded"),
        _zero(row, "meas_violations", "measured"),
        _judged(f"s_mean >= {S_MEAN_RATIO}·plant", row, ("s_mean", "s_plant_mean"),
                lambda s, sp: s >= S_MEAN_RATIO * sp, lambda s, sp: f"{_fmt(s)} vs {_fmt(sp)}"),
        _err_check(row),
        _judged(f"tau excess <= plant + {TAU_MARGIN_MNM} mN·m", row,
                ("tau_meas_excess_max_mNm", "tau_meas_excess_plant_mNm"),
                lambda t, tp: t <= tp + TAU_MARGIN_MNM,
                lambda t, tp: f"measured torque {_fmt(t)} mN·m above its bound vs the plant's {_fmt(tp)}"),
    ]


def checks_for(row: Mapping[str, Any], *, forged_sent: int | None = None, v1_sent: int | None = None,
               v1_counted: int | None = None, tick_ms: float | None = None,
               restarts: int | None = None) -> list[Check]:
    """The targets of ``row``'s scenario; an unknown scenario has none.

    Tracking scenarios (:data:`TRACKING_SCENARIOS`): :func:`_tracking_checks`; with ``tick_ms``
    (the driver tick the scenario asks for, ms) also that the run had that tick; with
    ``restarts`` (the driver restarts the scenario injects inside the run's window, > 0) also that
    the adapter saw at least as many restarts (a new boot_id) and resumed at least as often.

    Forgery: ``forged_sent`` = the attacker's authenticated-looking datagrams (replays, flipped
    byte, bumped sequence number) and ``v1_sent`` its version-1 datagrams (no tag at all): the
    robot must drop every one of them as ``auth_dropped``; the v1 ones are also counted apart
    (``v1_datagrams`` = ``v1_counted``, for the one clear log line).
    """
    sc = row["scenario"]
    out: list[Check] = []
    if sc in TRACKING_SCENARIOS:
        out += _tracking_checks(row)
        if tick_ms is not None:
            said = {"link": "the adapter's link counters",
                    "emulator": "the emulator's summary: the adapter reported no tick"}
            out.append(_judged(f"driver tick = {tick_ms:g} ms", row, ("tick_ms",),
                               lambda t: abs(t - tick_ms) <= TICK_TOL_MS,
                               lambda t: f"{t:g} ms ({said.get(row.get('tick_ms_source'), 'source unknown')})"))
        if restarts:
            for key in ("restarts", "resumed"):
                out.append(_judged(f"{key} >= {restarts}", row, (key,), lambda n: n >= restarts,
                                   lambda n: f"{n} (the driver restarted {restarts} time(s))"))
    elif sc == "severe":
        out.append(Check(name="supervised stop", passed=row["outcome"] == "supervised_stop",
                         detail=str(row["outcome"])))
        out.append(_judged(f"fault_to_stop <= {FAULT_TO_STOP_MAX_S} s", row, ("fault_to_stop_s",),
                           lambda f: f <= FAULT_TO_STOP_MAX_S, lambda f: f"{_fmt(f)} s"))
        out.append(_zero(row, "violations", "commanded"))
    elif sc == "forgery":
        out.append(_judged("forged_applied = 0", row, ("forged_applied",), lambda fa: fa == 0, str))
        ad = row.get("auth_dropped")
        # every forged datagram is counted as auth_dropped, the unauthenticated v1 ones included
        every = None if forged_sent is None else forged_sent + (v1_sent or 0)
        name = "auth_dropped >= forged sent"
        if ad is None or every is None:
            out.append(Check(name=name, passed=False, detail=_missing(
                *(["auth_dropped"] if ad is None else []),
                *(["forged sent (the attacker's report)"] if every is None else []))))
        else:
            out.append(Check(name=name, passed=ad >= every, detail=f"{ad} vs {every} sent"))
        if v1_sent is not None:
            out.append(Check(name="v1 datagrams all dropped", passed=v1_counted is not None and v1_counted >= v1_sent,
                             detail=f"{v1_counted} counted vs {v1_sent} sent" if v1_counted is not None
                             else "missing: v1_datagrams (the emulator summary)"))
    return out


def verdict(checks: Sequence[Check]) -> str:
    return "pass" if checks and all(c.passed for c in checks) else "FAIL"


def _fmt(x: Any) -> str:
    return "n/a" if x is None else (f"{x:.3g}" if isinstance(x, float) else str(x))


def _fmt_list(xs: Any) -> str:
    """x / y / z values as a reader writes them."""
    return " / ".join(_fmt(x) for x in xs) if isinstance(xs, list) else "n/a"


def _fmt_counts(d: Any) -> str:
    """θ / θ̇ / θ̈ counts of a violations record (``n/a`` when it has none)."""
    counts = [(d or {}).get(k) for k in VIOLATION_KEYS]
    return "n/a" if all(c is None for c in counts) else "/".join(_fmt(c) for c in counts)


# --- outputs -------------------------------------------------------------------------------------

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
        v = _fmt_counts(v)
    elif isinstance(v, list):
        v = _fmt_list(v)
    else:
        v = _fmt(v)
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
        f"{r['scenario']}\nrestarts {_fmt(r.get('restarts'))}\nresumed {_fmt(r.get('resumed'))}\n"
        f"clamps {_fmt(r.get('interpolation_clamps'))}" for r in rows], fontsize=6.5)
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
