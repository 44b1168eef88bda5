"""Absolute-deadline pacing of a real-time run (:class:`Pacer`), its overrun policies and the
error of the ``abort`` policy. See :mod:`cosim.core.master` for where it sits in a step."""

from __future__ import annotations

import array
import logging
import math
import time
from typing import Any, Callable

import numpy as np

from cosim.core.errors import CosimError
from cosim.core.records import PacingStats

log = logging.getLogger(__name__)


class OverrunError(CosimError):
    """A real-time step ended after its deadline under the ``abort`` overrun policy."""


class Pacer:
    """Absolute-deadline pacing: :meth:`wait` before step k, :meth:`finished` after it.

    Args:
        step_s: the period dt.
        policy: what an overrun does: ``warn`` (log the first and every 100th; later steps run at
            once until caught up), ``skip`` (deadlines move back by the whole periods missed),
            ``abort`` (:class:`OverrunError`).
        clock, sleep: time.monotonic and time.sleep (replaceable in tests).
        capacity: steps whose lateness is kept for the percentiles, preallocated so that recording
            allocates nothing in the loop (a longer run grows the buffer).
        on_slack: called with the seconds left before a deadline, before sleeping for it (the
            master collects young garbage there, see :mod:`cosim.core.realtime`).
    """

    def __init__(self, step_s: float, policy: str, *, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep, capacity: int = 0,
                 on_slack: Callable[[float], None] | None = None) -> None:
        self.step_s, self.policy = step_s, policy
        self._clock, self._sleep, self._on_slack = clock, sleep, on_slack
        self._t0 = 0.0
        self.steps = self.overruns = self.skipped_periods = 0
        self.max_lateness_s = self.slept_s = 0.0
        self._lateness = array.array("d", bytes(8 * max(capacity, 1)))

    def start(self) -> None:
        self._t0 = self._clock()

    def now(self) -> float:
        return self._clock()

    def wait(self, k: int) -> None:
        """Sleep until step k's deadline t0 + k·dt (no sleep when it has passed)."""
        deadline = self._t0 + k * self.step_s
        remaining = deadline - self._clock()
        if remaining > 0 and self._on_slack is not None:
            self._on_slack(remaining)
            remaining = deadline - self._clock()
        if remaining > 0:
            self._sleep(remaining)
            self.slept_s += remaining

    def finished(self, k: int, ended_at: float | None = None) -> None:
        """Step k is done (at ``ended_at``, default now): count it, handle an overrun per the policy."""
        late = (self._clock() if ended_at is None else ended_at) - (self._t0 + (k + 1) * self.step_s)
        if self.steps >= len(self._lateness):
            self._lateness.extend(array.array("d", bytes(8 * len(self._lateness))))  # doubles
        self._lateness[self.steps] = late
        self.steps += 1
        if late <= 0:
            return
        self.overruns += 1
        self.max_lateness_s = max(self.max_lateness_s, late)
        if self.policy == "abort":
            raise OverrunError(f"real-time step {k} (t = {k * self.step_s:.6g} s) ended {late * 1e3:.2f} ms after "
                               f"its deadline (experiment.overrun = 'abort')")
        if self.policy == "skip":
            missed = math.ceil(late / self.step_s)
            self.skipped_periods += missed
            self._t0 += missed * self.step_s
        if self.overruns == 1 or self.overruns % 100 == 0:
            log.warning("real-time step %d ended %.2f ms late (%d overruns so far, policy %s)", k, late * 1e3,
                        self.overruns, self.policy)

    def lateness_s(self) -> list[float]:
        """Every step's lateness so far, s (negative: ended before its deadline)."""
        return self._lateness[:self.steps].tolist()

    def stats(self, *, gc: dict[str, Any] | None = None, priority: dict[str, Any] | None = None) -> PacingStats:
        pct: list[float | None] = [None, None, None]
        if self.steps:
            ms = np.frombuffer(self._lateness, dtype=float, count=self.steps) * 1e3
            pct = [round(float(v), 3) for v in (np.percentile(ms, 50), np.percentile(ms, 99), ms.max())]
        return PacingStats(policy=self.policy, steps=self.steps, overruns=self.overruns,
                           max_lateness_ms=round(self.max_lateness_s * 1e3, 3), skipped_periods=self.skipped_periods,
                           slept_s=round(self.slept_s, 6), lateness_ms_p50=pct[0], lateness_ms_p99=pct[1],
                           lateness_ms_max=pct[2], gc=gc, priority=priority)

