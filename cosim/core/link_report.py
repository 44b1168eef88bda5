"""A HIL link's counters in a run's record: run.json ``"link"`` and the ``cosim run`` summary line.

A component with a String output named ``link_counters`` (the HIL adapter, ``HilAdapter.fmu``)
publishes its link's counters there as a JSON object every step. The master keeps the final
value (read once more from the FMU when a step fails, so a watchdog trip's counters are the ones
recorded) and writes it into run.json as ``"link"``: the object itself when one component has
the output, ``{component: object}`` when several do. A value that is not a JSON object is
recorded as ``{"error": ..., "raw": <its first 200 characters>}``, so run.json stays valid JSON;
an empty value (nothing published, e.g. the link never opened) records nothing.

This module knows only the output's name and that it holds a JSON object of counters; what the
counters mean is the adapter's (``docs/hil-protocol.md``, "Counters").
"""

from __future__ import annotations

import json
from typing import Any, Mapping, Sequence

#: The String output that carries a component's link counters (JSON object).
LINK_COUNTERS_OUTPUT = "link_counters"
#: Entries that describe the link rather than count events: left out of "non-zero counters".
_DESCRIPTORS = ("protocol", "tick_ms")
_RAW_CHARS = 200


def link_slots(columns: Sequence[Any]) -> dict[str, int]:
    """``{component: column index}`` of every String output named :data:`LINK_COUNTERS_OUTPUT`."""
    return {c.component: i for i, c in enumerate(columns)
            if c.variable == LINK_COUNTERS_OUTPUT and c.type == "String"}


def parse_counters(component: str, text: Any) -> dict[str, Any] | None:
    """The counters object in ``text`` (the output's value); None when it is empty; an
    ``{"error", "raw"}`` record when it is not a JSON object."""
    if isinstance(text, bytes):
        text = text.decode("utf-8", "replace")
    text = "" if text is None else str(text)
    if not text.strip():
        return None
    try:
        value = json.loads(text)
    except ValueError as exc:
        return {"error": f"{component}.{LINK_COUNTERS_OUTPUT}: expected a JSON object, got text that does not "
                         f"parse ({exc})", "raw": text[:_RAW_CHARS]}
    if not isinstance(value, dict):
        return {"error": f"{component}.{LINK_COUNTERS_OUTPUT}: expected a JSON object, got a "
                         f"{type(value).__name__}", "raw": text[:_RAW_CHARS]}
    return value


def link_counters(slots: Mapping[str, int], values: Sequence[Any]) -> dict[str, dict[str, Any]]:
    """``{component: counters}`` for the final ``values`` (components that published nothing left out)."""
    parsed = {name: parse_counters(name, values[slot]) for name, slot in slots.items()}
    return {name: record for name, record in parsed.items() if record is not None}


def run_json_link(by_component: Mapping[str, Mapping[str, Any]]) -> Any:
    """run.json's ``"link"``: the one component's counters, or ``{component: counters}`` when
    several components published theirs; None when none did."""
    if not by_component:
        return None
    if len(by_component) == 1:
        return dict(next(iter(by_component.values())))
    return {name: dict(counters) for name, counters in by_component.items()}


def _nonzero(counters: Mapping[str, Any], prefix: str = "") -> list[str]:
    out = []
    for key, value in counters.items():
        if not prefix and key in _DESCRIPTORS:
            continue
        if isinstance(value, Mapping):
            out.extend(_nonzero(value, f"{prefix}{key}."))
        elif isinstance(value, (int, float)) and not isinstance(value, bool) and value:
            out.append(f"{prefix}{key}={value:g}" if isinstance(value, float) else f"{prefix}{key}={value}")
    return out


def _one_line(counters: Mapping[str, Any]) -> str:
    if "error" in counters and "raw" in counters:
        return f"unreadable ({counters['error']})"
    named = ", ".join(_nonzero(counters)) or "every counter 0"
    described = ", ".join(f"{k} {counters[k]:g}" if isinstance(counters[k], float) else f"{k} {counters[k]}"
                          for k in _DESCRIPTORS if isinstance(counters.get(k), (int, float)))
    return f"{named} ({described})" if described else named


def summary_line(by_component: Mapping[str, Mapping[str, Any]] | None) -> str | None:
    """``"link: auth_dropped=3, stale_samples=12 (protocol 3, tick_ms 10)"``: every non-zero
    counter (``dropped`` entries as ``dropped.<reason>``), then what describes the link; one
    ``link <component>: ...`` part per component when several have counters. None without any."""
    if not by_component:
        return None
    if len(by_component) == 1:
        return f"link: {_one_line(next(iter(by_component.values())))}"
    return "; ".join(f"link {name}: {_one_line(counters)}" for name, counters in by_component.items())


__all__ = ["LINK_COUNTERS_OUTPUT", "link_counters", "link_slots", "parse_counters", "run_json_link", "summary_line"]
