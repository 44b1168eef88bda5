"""The records of a run: its logged columns, what observers get, its outcome and pacing.

Shared by the master (:mod:`cosim.core.master`), the run logs (:mod:`cosim.core.run_log`) and the
errors (:class:`cosim.core.errors.RunFailed` carries a :class:`RunResult`); they import nothing
else of the master."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, Sequence

from cosim.core.system_records import SystemConfig


#: File names a run writes into its output folder.
TRAJECTORY_CSV = "trajectory.csv"


RUN_JSON = "run.json"


@dataclass(frozen=True, kw_only=True)
class Column:
    """One logged output: ``component.variable [unit]``."""

    component: str
    variable: str
    unit: str
    type: str

    @property
    def header(self) -> str:
        return f"{self.component}.{self.variable} [{self.unit}]"


@dataclass(frozen=True, kw_only=True)
class RunInfo:
    """What observers learn at the start of a run."""

    system: SystemConfig
    columns: tuple[Column, ...]
    n_steps: int
    step_s: float
    out_dir: Path


@dataclass(frozen=True, kw_only=True)
class RunResult:
    """The outcome of a run.

    Attributes:
        status: ``"completed"`` or ``"failed: <exception>"``.
        steps: steps completed (rows written = steps + 1, the first at t_0).
        n_steps: steps planned (stop_time_s / step_s).
        stop_reason: why a completed run ended (stop time reached, or the stop condition met
            and when); None for a failed run.
        pacing: real-time statistics (a paced run only).
        supervised_stop: ``{"component", "code", "reason", "t_fault_s", "t_halted_s"}`` when a
            component's ``fault`` output ended the run (``t_halted_s`` None: not halted within
            the grace time).
        injected_stalls: ``{"duration_s", "period_s", "count", "slept_s"}`` when the run was
            asked to stall (:class:`StallInjection`).
        link: ``{component: counters}``, the final value of every component's ``link_counters``
            output (a HIL link's counters, :mod:`cosim.core.link_report`); None when no component
            published any.
    """

    status: str
    out_dir: Path
    csv_path: Path
    run_json_path: Path
    steps: int
    n_steps: int
    step_s: float
    stop_time_s: float
    wall_time_s: float
    error: str | None = None
    stop_reason: str | None = None
    pacing: "PacingStats | None" = None
    supervised_stop: dict[str, Any] | None = None
    injected_stalls: dict[str, Any] | None = None
    link: dict[str, dict[str, Any]] | None = None

    @property
    def completed(self) -> bool:
        return self.status == "completed"


@dataclass(frozen=True, kw_only=True)
class PacingStats:
    """How a real-time run kept to the wall clock.

    Attributes:
        policy: the overrun policy (warn, skip, abort).
        steps: steps paced.
        overruns: steps that ended after their deadline t0 + (k+1)·dt.
        max_lateness_ms: the largest such lateness, ms (0 without overruns).
        skipped_periods: whole periods the deadlines were moved back by (policy skip).
        slept_s: total time slept waiting for deadlines, s.
        lateness_ms_p50, lateness_ms_p99, lateness_ms_max: percentiles (linear interpolation,
            numpy's default) and maximum of every step's lateness = end of its stepping minus its
            deadline, ms; negative = the step ended that long before its deadline (slack). None
            before the first step.
        gc, priority: what :class:`cosim.core.realtime.RealtimeSection` did (young collections in
            slack time, frozen objects; the scheduling priority obtained or why none).
    """

    policy: str
    steps: int
    overruns: int
    max_lateness_ms: float
    skipped_periods: int
    slept_s: float
    lateness_ms_p50: float | None = None
    lateness_ms_p99: float | None = None
    lateness_ms_max: float | None = None
    gc: dict[str, Any] | None = None
    priority: dict[str, Any] | None = None


class Observer(Protocol):
    """A hook into a run (logging, summaries, plots). Exceptions it raises fail the run."""

    def on_start(self, run: RunInfo) -> None: ...

    def on_step(self, step: int, t_s: float, values: Sequence[Any]) -> None: ...

    def on_end(self, result: RunResult) -> None: ...

