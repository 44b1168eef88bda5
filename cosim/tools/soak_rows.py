"""The HIL soak's rows: one per scenario, read from the files its runs left (run.json,
summary.json, trajectory.csv, the emulator's summary JSON).

Pure file reading and arithmetic (no processes): :mod:`cosim.tools.hil_soak` runs the scenarios and
calls :func:`build_row` after each one, so every number here can be tested from synthetic files;
:mod:`cosim.tools.soak_verdicts` judges the rows, :mod:`cosim.tools.soak_report` writes them out.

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
from typing import Any, Mapping

from cosim.paper.tracking_report import ReportError, read_trajectory

log = logging.getLogger(__name__)

ROW_KEYS = ("scenario", "outcome", "stop_reason", "err_max_mm", "err_plant_max_mm", "s_mean", "s_plant_mean",
            "violations", "meas_violations", "meas_violations_plant", "tau_excess_max_mNm",
            "tau_meas_excess_max_mNm", "tau_meas_excess_plant_mNm", "missed_commands", "stale_samples",
            "lateness_ms_p99", "auth_dropped", "other_version_dropped", "forged_applied", "fault_to_stop_s",
            "tick_ms", "tick_ms_source", "interpolation_clamps", "restarts", "resumed")
OUTCOMES = ("completed", "supervised_stop", "failed")
VIOLATION_KEYS = ("theta", "theta_dot", "theta_ddot")
STEP_S = 0.01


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


def as_int(x: Any) -> int | None:
    """``x`` as an int when it is a finite number (not a bool), else None."""
    return int(x) if isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) else None


def as_float(x: Any) -> float | None:
    """``x`` as a float when it is a finite number (not a bool), else None."""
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
        return as_int(col[-1]) if col is not None and col.size else None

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
    tau, bound = as_float(s.get("tau_abs_max_mNm")), as_float((s.get("bounds") or {}).get("tau_max_mnm"))
    return None if tau is None or bound is None else max(tau - bound, 0.0)


def _counts(doc: Any) -> dict[str, int | None]:
    """{theta, theta_dot, theta_ddot} counts of a violations record (None for each one missing)."""
    d = doc if isinstance(doc, Mapping) else {}
    return {k: as_int(d.get(k)) for k in VIOLATION_KEYS}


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
    outcome, reason = _outcome(run, error)
    facts = csv_facts(run_dir / "trajectory.csv")
    row = {"scenario": scenario, "outcome": outcome, "stop_reason": reason,
           **_motion_fields(summary, plant_summary or {}), **_link_fields(run, emu, facts)}
    assert tuple(row) == ROW_KEYS
    return row


def _outcome(run: Mapping[str, Any] | None, error: str | None) -> tuple[str, str | None]:
    """(outcome, stop_reason) of run.json, an orchestration error first: such an error fails the row."""
    outcome, reason = outcome_of(run)
    if error is not None:  # the orchestration's error first, what the files say after it
        reason = f"{error}; {reason}" if outcome == "failed" and reason else error
        outcome = "failed"
    return outcome, reason


def _motion_fields(summary: Mapping[str, Any], plant: Mapping[str, Any]) -> dict[str, Any]:
    """The motion and torque of a row: the HIL run's summary.json, then the plant reference's."""
    violations = summary.get("violations") or {}
    return {
        "err_max_mm": summary.get("err_max_mm"),
        "err_plant_max_mm": plant.get("err_max_mm"),
        "s_mean": as_float(summary.get("s_mean")),
        "s_plant_mean": as_float(plant.get("s_mean")),
        "violations": _counts(violations),
        "meas_violations": _counts(summary.get("violations_measured")),
        "meas_violations_plant": _counts(plant.get("violations_measured")),
        "tau_excess_max_mNm": as_float(violations.get("tau_excess_max_mNm")),
        "tau_meas_excess_max_mNm": tau_meas_excess(summary),
        "tau_meas_excess_plant_mNm": tau_meas_excess(plant),
    }


def _link_fields(run: Mapping[str, Any] | None, emu: Mapping[str, Any], facts: CsvFacts) -> dict[str, Any]:
    """The link of a row: the emulator's summary, the adapter's counters (trajectory.csv's last row,
    run.json's ``"link"``), the master's lateness and the time from the injected stall to the fault."""
    emu_auth, csv_auth = as_int(emu.get("auth_dropped")), facts.auth_dropped
    realtime = (run or {}).get("realtime") or {}
    link = link_counters(run) or {}
    tick_ms, tick_source = _link_or_emulator("tick_ms", as_float, link, emu)
    return {
        "missed_commands": as_int(emu.get("missed_commands")),
        "stale_samples": facts.stale_samples,
        "lateness_ms_p99": as_float(realtime.get("lateness_ms_p99")),
        "auth_dropped": emu_auth + csv_auth if emu_auth is not None and csv_auth is not None else None,
        # the robot's bad_version drops: copies of the HELLO of the version it does not speak (the
        # adapter's auto mode sends both), which a replaying attacker sends on too
        "other_version_dropped": as_int((emu.get("dropped") or {}).get("bad_version", 0)),
        "forged_applied": as_int(emu.get("foreign_applied")),
        "fault_to_stop_s": _fault_to_stop_s(facts, emu),
        "tick_ms": tick_ms,
        "tick_ms_source": tick_source,
        "interpolation_clamps": _link_or_emulator("interp_clamps", as_int, link, emu)[0],
        "restarts": as_int(link.get("restarts")),
        "resumed": as_int(link.get("resumed")),
    }


def _fault_to_stop_s(facts: CsvFacts, emu: Mapping[str, Any]) -> float | None:
    """First CSV time with a controller fault minus the time the emulator applied its stall, s;
    None unless both exist."""
    applied_step = as_int(emu.get("stall_injected_applied_step"))
    if facts.first_fault_s is None or applied_step is None:
        return None
    return round(facts.first_fault_s - applied_step * STEP_S, 6)


def _link_or_emulator(key: str, conv: Any, link: Mapping[str, Any],
                      emu: Mapping[str, Any]) -> tuple[Any, str | None]:
    """(value, "link" | "emulator") of the first source that has ``key`` (the adapter's link
    counters, then the emulator's summary and its ``other`` object), converted by ``conv``;
    (None, None) when none has it."""
    emu_other = emu.get("other") if isinstance(emu.get("other"), Mapping) else {}
    for source, value in (("link", link.get(key)), ("emulator", emu.get(key)), ("emulator", emu_other.get(key))):
        if conv(value) is not None:
            return conv(value), source
    return None, None


def failed_row(scenario: str, error: str) -> dict[str, Any]:
    """A row for a scenario that produced nothing to read."""
    row: dict[str, Any] = {k: None for k in ROW_KEYS}
    row.update(scenario=scenario, outcome="failed", stop_reason=error)
    for key in ("violations", "meas_violations", "meas_violations_plant"):
        row[key] = {k: None for k in VIOLATION_KEYS}
    return row


# --- how a row's values are written (soak.md, the verdicts' details) -----------------------------

def fmt(x: Any) -> str:
    """One value as a reader writes it: ``n/a`` when missing, floats to 3 significant digits."""
    return "n/a" if x is None else (f"{x:.3g}" if isinstance(x, float) else str(x))


def fmt_list(xs: Any) -> str:
    """x / y / z values as a reader writes them."""
    return " / ".join(fmt(x) for x in xs) if isinstance(xs, list) else "n/a"


def fmt_counts(d: Any) -> str:
    """θ / θ̇ / θ̈ counts of a violations record (``n/a`` when it has none)."""
    counts = [(d or {}).get(k) for k in VIOLATION_KEYS]
    return "n/a" if all(c is None for c in counts) else "/".join(fmt(c) for c in counts)
