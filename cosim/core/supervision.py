"""Supervised stops and injected stalls: a component's ``fault`` output watched until it reports
``halted`` (:class:`Supervision`, :class:`SupervisedStop`), and the master's periodic stall for
soak tests (:class:`StallInjection`). See :mod:`cosim.core.master`."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any, Sequence

from cosim.core.errors import ConfigError, CosimError
from cosim.core.system_records import FmuComponent, SystemConfig, outputs_of

log = logging.getLogger(__name__)


#: Seconds a component that raised its ``fault`` output gets to report ``halted`` before the run ends.
FAULT_GRACE_S = 5.0


#: Outputs by which a component asks for a supervised stop (design: HIL v2, master).
FAULT_OUTPUT, FAULT_REASON_OUTPUT, HALTED_OUTPUT = "fault", "fault_reason", "halted"


_STEP_TOL = 1e-9


class SupervisedStop(CosimError):
    """A component's supervisor stopped the run: its Integer output ``fault`` turned nonzero.

    Attributes:
        record: ``{"component", "code", "reason", "t_fault_s", "t_halted_s"}`` (run.json's
            ``supervised_stop``).
    """

    def __init__(self, record: dict[str, Any], grace_s: float) -> None:
        self.record = record
        halted = (f"halted at t = {record['t_halted_s']:.6g} s" if record["t_halted_s"] is not None
                  else f"not halted within {grace_s:g} s")
        super().__init__(f"{record['component']}: {record['reason']} (fault {record['code']} at "
                         f"t = {record['t_fault_s']:.6g} s, {halted})")


@dataclass(frozen=True, kw_only=True)
class StallInjection:
    """Fault injection for soaks: the master's loop sleeps ``duration_s`` (wall clock) before the
    step that starts at every multiple of ``period_s`` of simulated time (never at t = 0), as a
    master stalled by the OS would.

    Raises:
        ConfigError: a value is not a positive finite number, or ``period_s`` is not a whole number of steps.
    """

    duration_s: float
    period_s: float

    def __post_init__(self) -> None:
        for name in ("duration_s", "period_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ConfigError(f"--inject-stall {name}: expected a positive number of seconds, got {v!r}")

    @classmethod
    def parse(cls, text: str) -> "StallInjection":
        """``"DURATION_S,PERIOD_S"`` (e.g. ``"0.15,3"``)."""
        parts = text.split(",")
        try:
            if len(parts) != 2:
                raise ValueError
            duration, period = float(parts[0]), float(parts[1])
        except ValueError:
            raise ConfigError(f"--inject-stall: expected DURATION_S,PERIOD_S (two numbers, e.g. 0.15,3), "
                              f"got {text!r}") from None
        return cls(duration_s=duration, period_s=period)

    def period_steps(self, step_s: float) -> int:
        n = self.period_s / step_s
        if round(n) < 1 or abs(n - round(n)) > _STEP_TOL * max(1.0, n):
            raise ConfigError(f"--inject-stall period_s: expected a whole number of {step_s} s steps, "
                              f"got {self.period_s!r}")
        return int(round(n))


class Supervision:
    """Watches every component with an Integer output ``fault`` after each step (see run_system)."""

    def __init__(self, system: SystemConfig, slot: dict[tuple[str, str], int], grace_s: float) -> None:
        self.grace_s = grace_s
        self.watch: list[tuple[str, int, int, int]] = []  # (component, fault, reason or -1, halted or -1)
        for comp in system.components:
            outs = {v.name: v for v in outputs_of(comp)}
            fault = outs.get(FAULT_OUTPUT)
            if not isinstance(comp, FmuComponent) or fault is None or fault.type != "Integer":
                continue
            reason, halted = outs.get(FAULT_REASON_OUTPUT), outs.get(HALTED_OUTPUT)
            self.watch.append((comp.name, slot[(comp.name, FAULT_OUTPUT)],
                               slot[(comp.name, reason.name)] if reason is not None and reason.type == "String" else -1,
                               slot[(comp.name, halted.name)] if halted is not None and halted.type == "Boolean" else -1))
        self.record: dict[str, Any] | None = None
        self._reason_slot = self._halted_slot = -1

    def check(self, values: Sequence[Any], t_s: float) -> bool:
        """After the step logged at ``t_s``: True when the run must end now (halted or grace over)."""
        rec = self.record
        if rec is None:
            for name, f, r, h in self.watch:
                if values[f]:
                    rec = self.record = {"component": name, "code": int(values[f]), "reason": "",
                                         "t_fault_s": t_s, "t_halted_s": None}
                    self._reason_slot, self._halted_slot = r, h
                    log.warning("%s raised fault %d at t = %.6g s: stepping until it halts (at most %g s)",
                                name, rec["code"], t_s, self.grace_s)
                    break
            else:
                return False
        if not rec["reason"]:  # the reason may come a step after the code
            text = str(values[self._reason_slot]) if self._reason_slot >= 0 else ""
            rec["reason"] = text
        if self._halted_slot >= 0 and values[self._halted_slot]:
            rec["t_halted_s"] = t_s
            return True
        return t_s - rec["t_fault_s"] >= self.grace_s - _STEP_TOL

    def error(self) -> SupervisedStop:
        assert self.record is not None
        if not self.record["reason"]:
            self.record["reason"] = f"{self.record['component']}.fault = {self.record['code']} (no fault_reason)"
        return SupervisedStop(self.record, self.grace_s)

