"""The robot emulator's counters summed up: the dictionary the soak reads (``docs/hil-protocol.md``,
"Emulator"), its JSON file and the one line the CLI prints (:class:`cosim.hil.emulator.RobotEmulator`
calls these)."""

from __future__ import annotations

import collections
import json
import os
from pathlib import Path
from typing import Any, Mapping

from cosim.hil.protocol import AUTH_REASONS, DropReason

__all__ = ["auth_dropped", "summary_dict", "summary_line", "write_summary"]


def auth_dropped(counters: collections.Counter[str]) -> int:
    """Datagrams dropped because they could not be authenticated as new (forged, replayed, other key)."""
    return sum(counters[r.value] for r in AUTH_REASONS)


def summary_dict(counters: collections.Counter[str], inbound: Mapping[str, int], outbound: Mapping[str, int], *,
                 stall_injected_tick: int | None, stall_injected_applied_step: int | None,
                 protocol: int = 2, tick_ms: float = 10.0) -> dict[str, Any]:
    """Every counter: the emulator's ``counters``, the fault counts of the ``inbound`` and ``outbound``
    channels, where the stall was injected, and the protocol and driver tick served.

    Version 3's: ``interp_clamps`` (plan steps whose reference acceleration was clamped),
    ``missed_ticks`` (driver ticks skipped because the process ran late), ``restarts`` (simulated
    driver restarts), ``pending_sessions`` (handshakes answered with a WELCOME); ``sessions``
    counts the sessions that became current. ``ticks`` counts driver ticks (plan steps in v2)."""
    c = counters
    out: dict[str, Any] = {name: c[name] for name in (
        "ticks", "commands_applied", "missed_commands", "plan_points_followed", "braking_ticks",
        "foreign_applied", "sessions", "interp_clamps", "missed_ticks", "restarts", "pending_sessions")}
    out["protocol"] = protocol
    out["tick_ms"] = tick_ms
    out["auth_dropped"] = auth_dropped(c)
    out["v1_datagrams"] = c[DropReason.VERSION_1.value]
    out["stall_injected_tick"] = stall_injected_tick
    out["stall_injected_applied_step"] = stall_injected_applied_step
    out["dropped"] = {r.value: c[r.value] for r in DropReason if c[r.value]}
    out["faults"] = {f"in_{k}": v for k, v in sorted(inbound.items())}
    out["faults"].update({f"out_{k}": v for k, v in sorted(outbound.items())})
    reasons = {r.value for r in DropReason}
    out["other"] = {k: v for k, v in sorted(c.items()) if k not in reasons and k not in out}
    return out


def write_summary(summary: dict[str, Any], path: Path) -> None:
    """Write ``summary`` as JSON to ``path`` atomically (a reader never sees half a file)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(summary, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, path)


def summary_line(summary: dict[str, Any]) -> str:
    """One line of counters, ``name=value`` sorted by name, the groups flattened."""
    flat = {k: v for k, v in summary.items() if not isinstance(v, dict)}
    for group in ("dropped", "faults", "other"):
        flat.update(summary[group])
    return ", ".join(f"{k}={v}" for k, v in sorted(flat.items()))
