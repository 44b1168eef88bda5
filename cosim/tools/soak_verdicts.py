"""The HIL soak's targets: the checks each scenario's row must pass, and the verdict they give.

A tolerable fault (:data:`TRACKING_SCENARIOS`) must leave the run as the plant FMU's of the same
window leaves it; ``severe`` must end in a supervised stop soon after the stall; ``forgery`` must
see every forged datagram dropped. A check whose value is missing fails with a message naming
what was missing and where it comes from (:data:`SOURCES`): missing evidence is never a pass.
Reads rows of :mod:`cosim.tools.soak_rows`; :mod:`cosim.tools.soak_report` writes the verdicts.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Sequence

from cosim.tools.soak_rows import VIOLATION_KEYS, as_float, fmt, fmt_list

#: Targets. Scenarios whose faults a robot link must tolerate: they complete like the plant FMU does.
TRACKING_SCENARIOS = ("clean", "loss10", "burst", "delay", "stall", "cpu", "delay_stall", "loss_delay_stall",
                      "jitter_stall", "reorder_dup", "restart", "tick_1ms", "tick_2ms", "tick_4ms", "tick_8ms")
S_MEAN_RATIO = 0.9  # s_mean >= 0.9 * s_plant_mean
ERR_MARGIN_MM = 0.1  # each axis err_max_mm <= err_plant_max_mm + 0.1
TAU_MARGIN_MNM = 0.05  # tau_meas_excess_max_mNm <= tau_meas_excess_plant_mNm + 0.05
FAULT_TO_STOP_MAX_S = 0.25  # severe: the supervisor trips within 0.25 s of the injected stall
TICK_TOL_MS = 1e-6  # the driver tick the adapter reports (from tick_ns) against the one asked for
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
    counts = ", ".join(f"{k} {fmt(v.get(k))}" for k in VIOLATION_KEYS)
    if absent:
        return Check(name=name, passed=False, detail=f"missing: {', '.join(absent)} ({SOURCES[key]}); {counts}")
    return Check(name=name, passed=all(v[k] == 0 for k in VIOLATION_KEYS), detail=counts)


def _err_check(row: Mapping[str, Any]) -> Check:
    name = f"err_max <= plant + {ERR_MARGIN_MM} mm"
    e, ep = row.get("err_max_mm"), row.get("err_plant_max_mm")
    bad = [k for k, v in (("err_max_mm", e), ("err_plant_max_mm", ep))
           if not (isinstance(v, list) and len(v) == 3 and all(as_float(a) is not None for a in v))]
    if bad:
        return Check(name=name, passed=False, detail=_missing(*bad) + f" (got {fmt_list(e)} vs {fmt_list(ep)})")
    return Check(name=name, passed=all(a <= b + ERR_MARGIN_MM for a, b in zip(e, ep)),
                 detail=f"{fmt_list(e)} mm vs the plant's {fmt_list(ep)} mm")


def _tracking_checks(row: Mapping[str, Any]) -> list[Check]:
    """What a tolerable fault must leave as the plant FMU does: completed, the hard bounds held as
    commanded and as measured, the path speed, the errors and the measured torque near the plant's."""
    return [
        Check(name="completed", passed=row["outcome"] == "completed", detail=str(row["outcome"])),
        _zero(row, "violations", "commanded"),
        _zero(row, "meas_violations", "measured"),
        _judged(f"s_mean >= {S_MEAN_RATIO}·plant", row, ("s_mean", "s_plant_mean"),
                lambda s, sp: s >= S_MEAN_RATIO * sp, lambda s, sp: f"{fmt(s)} vs {fmt(sp)}"),
        _err_check(row),
        _judged(f"tau excess <= plant + {TAU_MARGIN_MNM} mN·m", row,
                ("tau_meas_excess_max_mNm", "tau_meas_excess_plant_mNm"),
                lambda t, tp: t <= tp + TAU_MARGIN_MNM,
                lambda t, tp: f"measured torque {fmt(t)} mN·m above its bound vs the plant's {fmt(tp)}"),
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
                           lambda f: f <= FAULT_TO_STOP_MAX_S, lambda f: f"{fmt(f)} s"))
        out.append(_zero(row, "violations", "commanded"))
    elif sc == "forgery":
        out.append(_judged("forged_applied = 0", row, ("forged_applied",), lambda fa: fa == 0, str))
        ad = row.get("auth_dropped")
        # every forged datagram is dropped: as auth_dropped (the unauthenticated v1 ones included), or
        # as bad_version when it is a copy of the adapter's HELLO of the version the robot does not speak
        every = None if forged_sent is None else forged_sent + (v1_sent or 0)
        if ad is not None:
            ad += row.get("other_version_dropped") or 0
        name = "auth_dropped (+ bad_version) >= forged sent"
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
