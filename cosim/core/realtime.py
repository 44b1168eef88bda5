"""Real-time hygiene for a paced run: no garbage-collector pauses inside a step, a higher priority.

The master (:mod:`cosim.core.master`) enters :class:`RealtimeSection` after set-up, when every FMU is
initialized, and leaves it on every exit path (completed, failed, interrupted):

- **Garbage collector.** On entry one full collection, then ``gc.freeze()`` moves every object
  alive after set-up (the FMUs' interpreters, casadi functions, ...) to a permanent generation the
  collector never scans again, and ``gc.disable()`` stops automatic collections, which would
  otherwise start inside whatever step happens to allocate the 700th container. Young objects
  are collected explicitly by :meth:`RealtimeSection.collect_young`, which the pacer calls only
  in slack time before a deadline with enough of it left. On exit ``gc.unfreeze()`` and the
  collector's state before entry (enabled or not) come back.
- **Priority.** ``sched_setscheduler`` SCHED_FIFO, else SCHED_RR, at a modest priority (the
  kernel's real-time throttling still leaves others 5 % of a core should the loop spin), else
  ``nice(-N)``; whatever was obtained, or why nothing was (typically EPERM without
  CAP_SYS_NICE), is reported, and the previous policy / niceness is restored on exit. Only the
  calling thread is changed (Linux schedules threads), which is the thread that steps the FMUs.

Every OS call goes through a :class:`OsApi` so tests can script what the OS allows.
"""

from __future__ import annotations

import gc
import logging
import os
import time
from dataclasses import dataclass, field
from typing import Any, Callable

log = logging.getLogger(__name__)

#: Real-time priority asked for (1..99 on Linux): above every normal task, below the kernel's
#: own real-time threads (watchdogs, interrupt threads run at 50 and above).
RT_PRIORITY = 10
#: Niceness decrease tried when no real-time policy is allowed.
NICE_DECREASE = 5
#: A young-generation collection runs only when at least this much slack is left before the
#: deadline (a gen-0/1 collection of a few thousand objects takes well under 1 ms here).
GC_MIN_SLACK_S = 0.003


@dataclass
class OsApi:
    """The OS calls used here (replaceable in tests)."""

    sched_getscheduler: Callable[[int], int] = field(default_factory=lambda: getattr(os, "sched_getscheduler", None))
    sched_getparam: Callable[[int], Any] = field(default_factory=lambda: getattr(os, "sched_getparam", None))
    sched_setscheduler: Callable[[int, int, Any], None] = field(
        default_factory=lambda: getattr(os, "sched_setscheduler", None))
    sched_param: Callable[[int], Any] = field(default_factory=lambda: getattr(os, "sched_param", None))
    nice: Callable[[int], int] = field(default_factory=lambda: os.nice)


def _policies() -> list[tuple[str, int]]:
    return [(name, getattr(os, name)) for name in ("SCHED_FIFO", "SCHED_RR") if hasattr(os, name)]


class PriorityGrant:
    """Raise this thread's scheduling priority; :meth:`restore` undoes it; :meth:`report` says what.

    Args:
        priority: the SCHED_FIFO / SCHED_RR priority to ask for.
        nice_decrease: N of the ``nice(-N)`` fallback.
        api: the OS calls.
    """

    def __init__(self, *, priority: int = RT_PRIORITY, nice_decrease: int = NICE_DECREASE,
                 api: OsApi | None = None) -> None:
        self.api = api or OsApi()
        self.priority, self.nice_decrease = priority, nice_decrease
        self.obtained = "none"  # SCHED_FIFO, SCHED_RR, nice or none
        self.attempts: list[str] = []  # "SCHED_FIFO 10: PermissionError: ..." per refusal
        self._previous: tuple[int, Any] | None = None
        self._nice_applied = 0

    def acquire(self) -> "PriorityGrant":
        api = self.api
        if api.sched_setscheduler is not None and api.sched_getscheduler is not None:
            try:
                self._previous = (api.sched_getscheduler(0), api.sched_getparam(0))
            except OSError as exc:
                self.attempts.append(f"sched_getscheduler: {type(exc).__name__}: {exc}")
            if self._previous is not None:
                for name, policy in _policies():
                    try:
                        api.sched_setscheduler(0, policy, api.sched_param(self.priority))
                    except OSError as exc:
                        self.attempts.append(f"{name} {self.priority}: {type(exc).__name__}: {exc}")
                        continue
                    self.obtained = name
                    return self
        else:
            self.attempts.append("sched_setscheduler: not available on this OS")
        try:
            before = api.nice(0)
            after = api.nice(-self.nice_decrease)
        except OSError as exc:
            self.attempts.append(f"nice -{self.nice_decrease}: {type(exc).__name__}: {exc}")
            return self
        self._nice_applied = before - after
        if self._nice_applied > 0:
            self.obtained = "nice"
        else:
            self.attempts.append(f"nice -{self.nice_decrease}: niceness stayed {after}")
        return self

    def restore(self) -> None:
        """Back to the policy / niceness before :meth:`acquire` (raising niceness is always allowed)."""
        try:
            if self.obtained.startswith("SCHED_") and self._previous is not None:
                self.api.sched_setscheduler(0, self._previous[0], self._previous[1])
            elif self._nice_applied > 0:
                self.api.nice(self._nice_applied)
        except OSError as exc:  # reported, never fatal: the run's outcome is already decided
            log.warning("could not restore the scheduling priority (%s): %s", self.obtained, exc)
            self.attempts.append(f"restore: {type(exc).__name__}: {exc}")
        self._nice_applied = 0
        self._previous = None

    def report(self) -> dict[str, Any]:
        """``{"obtained": SCHED_FIFO|SCHED_RR|nice|none, "priority" | "nice_decrease", "refused": [...]}``."""
        doc: dict[str, Any] = {"obtained": self.obtained}
        if self.obtained.startswith("SCHED_"):
            doc["priority"] = self.priority
        elif self.obtained == "nice":
            doc["nice_decrease"] = self.nice_decrease
        doc["refused"] = list(self.attempts)
        return doc


class RealtimeSection:
    """The stepping part of a real-time run: gc frozen and disabled, priority raised (see module doc).

    Use as a context manager; :meth:`report` is valid after exit too.

    Args:
        priority: try to raise the scheduling priority (False: leave it, report "not asked").
        api: the OS calls (tests).
        collect: gc.collect (tests count calls with it).
    """

    def __init__(self, *, priority: bool = True, api: OsApi | None = None,
                 collect: Callable[[int], int] = gc.collect, clock: Callable[[], float] = time.perf_counter) -> None:
        self._want_priority = priority
        self._grant = PriorityGrant(api=api) if priority else None
        self._collect, self._clock = collect, clock
        self._gc_was_enabled: bool | None = None
        self._host_froze = False
        self.frozen_objects = 0
        self.collections = 0
        self.collect_max_s = 0.0

    def __enter__(self) -> "RealtimeSection":
        self._gc_was_enabled = gc.isenabled()
        # gc.unfreeze() thaws everything: if the host process had frozen objects itself, leave
        # them frozen at exit (with ours) rather than thaw what we did not freeze.
        self._host_froze = gc.get_freeze_count() > 0
        self._collect(2)  # one full collection now, in set-up time, instead of one inside a step
        gc.freeze()
        self.frozen_objects = gc.get_freeze_count()
        gc.disable()
        try:
            if self._grant is not None:
                self._grant.acquire()
                if self._grant.obtained == "none":
                    log.info("real-time run at normal priority: %s", "; ".join(self._grant.attempts))
        except BaseException:
            # a with-statement calls __exit__ only once __enter__ has returned: undo here
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc: Any) -> None:
        try:
            if self._grant is not None:
                self._grant.restore()
        finally:  # whatever restoring the priority raises, the collector comes back
            if not self._host_froze:
                gc.unfreeze()
            if self._gc_was_enabled:
                gc.enable()

    def collect_young(self, slack_s: float) -> None:
        """Collect generation 0 (and 1 when it is due) if ``slack_s`` >= GC_MIN_SLACK_S and gen 0 is due."""
        if slack_s < GC_MIN_SLACK_S:
            return
        count0, count1, _ = gc.get_count()
        threshold0, threshold1, _ = gc.get_threshold()
        if count0 < threshold0:
            return
        t = self._clock()
        self._collect(1 if count1 >= threshold1 else 0)
        self.collect_max_s = max(self.collect_max_s, self._clock() - t)
        self.collections += 1

    def report(self) -> dict[str, Any]:
        """``{"gc": {...}, "priority": {...}}`` for run.json's ``realtime``."""
        gc_doc = {"frozen_objects": self.frozen_objects, "young_collections": self.collections,
                  "collect_ms_max": round(self.collect_max_s * 1e3, 3), "min_slack_ms": GC_MIN_SLACK_S * 1e3}
        prio = self._grant.report() if self._grant is not None else {"obtained": "none", "refused": ["not asked"]}
        return {"gc": gc_doc, "priority": prio}
