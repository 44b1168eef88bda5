"""The co-simulation master: steps a :class:`~cosim.system.SystemConfig` with fmpy's FMU2Slave.

Per step k (t_k = k·dt from the step counter, never accumulated), for each component in the
configured order (Gauss–Seidel): set its inputs from the latest outputs of their sources, call
``doStep(t_k, dt)``, read its outputs. A component earlier in the order therefore feeds the
values it produced in this step to the ones after it; a component later in the order feeds
its values from the previous step (one step of delay, made explicit by the order).
Initialization does one such pass too: every component enters initialization mode, then in
order its inputs are set, it leaves initialization mode and its outputs are read.

With ``coupling = "jacobi"`` every component of step k gets the outputs of the end of step k-1
instead, and nothing is exchanged before the first step: every connected input reads zero
(false) at step 0, as fmpy.ssp's ``simulate_ssp`` delivers it; with ``exchange_after_init`` the
outputs of initialization are handed over before the first step instead, as OMSimulator does. Both units then see one step of
delay, and the contract's ``state_valid`` / ``cmd_valid`` handshakes keep the zeros from being
taken for a state or a command.

Rows: one after initialization (t_0) and one after each step (t_{k+1}); an observer gets
``on_step(step, t_s, values)`` for each, ``values`` aligned with :attr:`RunInfo.columns`.
The run ends at the stop time, or earlier after the first step whose logged values satisfy the
experiment's ``stop_when`` condition (status completed either way; :attr:`RunResult.stop_reason`
and run.json say which).

Real time: when a component of the system has ``realtime = true`` (the HIL adapter: a robot
ticks on the wall clock), :class:`Pacer` holds step k until its absolute deadline
t0 + k·dt (``time.monotonic``; t0 = when the stepping starts, after initialization) and sleeps
only for that. A step whose components have stepped after t0 + (k+1)·dt is an overrun,
handled by the experiment's ``overrun`` policy (warn, skip or abort; see :mod:`cosim.system`).
The observers (the CSV row) run after that measurement, in the step's slack; a slow observer
shows up as a late start of the next step. The stepping runs inside a
:class:`cosim.realtime.RealtimeSection` (garbage collector frozen and disabled, young
collections only in slack time; SCHED_FIFO / SCHED_RR / nice when the OS allows; all restored on
every exit path). The counts, the lateness percentiles of every step and what the section
obtained go into :attr:`RunResult.pacing` and run.json (``"realtime": {...}``). Without a
realtime component the run goes as fast as it can. The per-step exchange works on ctypes
buffers allocated once per unit (:meth:`_FmuUnit.reader` / :meth:`_FmuUnit.writer`).

Supervised stop: a component with an Integer output ``fault`` (optional String
``fault_reason``, Boolean ``halted``) that turns nonzero is watched until it reports
``halted`` or :data:`FAULT_GRACE_S` pass; then the run fails with :class:`SupervisedStop`
(status ``failed: supervised stop: <reason>``, run.json ``supervised_stop``, CSV complete).

Every FMI status is checked in one place (:meth:`_FmuUnit._call`) and turned into a
:class:`~cosim.errors.FmiCallError` with the component name and the FMU's log messages (the FMUs
are instantiated with logging on; a logger callback collects them). FMU instances and their
extraction directories are released on every path through one ``ExitStack``: each instance is
terminated, and freed with fmi2FreeInstance unless it is a pythonfmu FMU, whose free corrupts
the shared interpreter; no library is ever unloaded (see :meth:`_FmuUnit.release`).
"""

from __future__ import annotations

import array
import collections
import contextlib
import json
import logging
import math
import operator
import os
import tempfile
import time
from ctypes import byref
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Protocol, Sequence

import numpy as np
from fmpy import extract
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (FMU2Slave, fmi2Boolean, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, fmi2Integer, fmi2Real, fmi2ValueReference)

from cosim.errors import ConfigError, CosimError, FmiCallError, RunFailed
from cosim.fmu_build import check_bundle_conflicts, read_bundle_manifest
from cosim.schedule import Schedule
from cosim.system import FmuComponent, ScheduleComponent, SystemConfig, outputs_of

log = logging.getLogger(__name__)

#: Modules FMUs have brought into this process: {module: (digest, origin)}. One interpreter is
#: shared by every FMU a process loads, so later FMUs are checked against it (see fmu_build).
_PROCESS_BUNDLES: dict[str, tuple[str, str]] = {}
_FMI_LABELS = ["OK", "WARNING", "DISCARD", "ERROR", "FATAL", "PENDING"]
#: File names a run writes into its output folder.
TRAJECTORY_CSV = "trajectory.csv"
RUN_JSON = "run.json"
_MESSAGES_KEPT = 200
#: ctypes element per FMI type for the preallocated exchange buffers (Strings go through fmpy).
_CTYPE = {"Real": fmi2Real, "Integer": fmi2Integer, "Enumeration": fmi2Integer, "Boolean": fmi2Boolean}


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

    @property
    def completed(self) -> bool:
        return self.status == "completed"


class OverrunError(CosimError):
    """A real-time step ended after its deadline under the ``abort`` overrun policy."""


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
        gc, priority: what :class:`cosim.realtime.RealtimeSection` did (young collections in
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
            master collects young garbage there, see :mod:`cosim.realtime`).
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


class _RunExtras:
    """Adds ``realtime``, ``supervised_stop`` and ``injected_stalls`` to run.json after the status
    file has written it (each only when the run has it)."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def on_start(self, run: "RunInfo") -> None:
        pass

    def on_step(self, step: int, t_s: float, values: Sequence[Any]) -> None:
        pass

    def on_end(self, result: RunResult) -> None:
        extras = {"realtime": asdict(result.pacing) if result.pacing is not None else None,
                  "supervised_stop": result.supervised_stop, "injected_stalls": result.injected_stalls}
        extras = {k: v for k, v in extras.items() if v is not None}
        if not extras or not self.path.is_file():
            return
        doc = json.loads(self.path.read_text())
        doc.update(extras)
        tmp = self.path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(doc, indent=2) + "\n")
        os.replace(tmp, self.path)


class Observer(Protocol):
    """A hook into a run (logging, summaries, plots). Exceptions it raises fail the run."""

    def on_start(self, run: RunInfo) -> None: ...

    def on_step(self, step: int, t_s: float, values: Sequence[Any]) -> None: ...

    def on_end(self, result: RunResult) -> None: ...


# --- FMU log messages ----------------------------------------------------------------------------
# fmpy's native logger proxy (which formats the variadic message) keeps one Python logger per
# process, so every FMU instance shares one callback struct and messages are routed to their
# component by instance name (the component name, unique in a system).
_LOG_ROUTES: dict[str, "_FmuUnit"] = {}
_CALLBACKS: list[fmi2CallbackFunctions] = []  # created once, kept alive for the process


def _route_log(_env: Any, instance: bytes | None, status: int, _category: bytes | None,
               message: bytes | None) -> None:
    name = (instance or b"").decode("utf-8", "replace")
    text = (message or b"").decode("utf-8", "replace")
    unit = _LOG_ROUTES.get(name)
    if unit is not None:
        unit.on_log(status, text)
    else:
        log.warning("FMU instance %r (not in this run) logged: %s", name, text)


def _callbacks() -> fmi2CallbackFunctions:
    if not _CALLBACKS:
        from fmpy import calloc, free
        from fmpy.logging import addLoggerProxy

        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(_route_log)
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        addLoggerProxy(byref(cb))
        _CALLBACKS.append(cb)
    return _CALLBACKS[0]


# --- units ---------------------------------------------------------------------------------------

class _Plan:
    """Value references grouped by FMI type with the cache slots they read from / write to."""

    def __init__(self) -> None:
        self.groups: dict[str, tuple[list[int], list[int]]] = {}

    def add(self, typ: str, vr: int, slot: int) -> None:
        vrs, slots = self.groups.setdefault(typ, ([], []))
        vrs.append(vr)
        slots.append(slot)


class _FmuUnit:
    """One FMU instance behind the thin FMI boundary; every call goes through :meth:`_call`."""

    def __init__(self, comp: FmuComponent, stack: contextlib.ExitStack) -> None:
        self.name = comp.name
        self.comp = comp
        self.messages: collections.deque[str] = collections.deque(maxlen=_MESSAGES_KEPT)
        self.state = "loaded"  # -> instantiated -> initializing -> initialized -> terminated | error | fatal
        unzip = stack.enter_context(tempfile.TemporaryDirectory(prefix=f"cosim_{comp.name}_"))
        extract(str(comp.fmu), unzipdir=unzip)
        iface = comp.interface
        self.fmu = FMU2Slave(guid=iface.guid, unzipDirectory=unzip, modelIdentifier=iface.model_identifier,
                             instanceName=comp.name)
        # ExitStack unwinds last-in first-out: release (which may terminate, and the FMU log while
        # doing so) runs before the log route goes, so those messages still reach this component.
        _LOG_ROUTES[comp.name] = self
        stack.callback(_LOG_ROUTES.pop, comp.name, None)
        stack.callback(self.release)

    def on_log(self, status: int, text: str) -> None:
        label = _FMI_LABELS[status] if 0 <= status < len(_FMI_LABELS) else str(status)
        self.messages.append(f"[{label}] {text}")
        # Errors and fatals reach the user inside FmiCallError; only warnings need logging here.
        log.log(logging.WARNING if status == 1 else logging.DEBUG, "%s [%s] %s", self.name, label, text)

    def _call(self, function: str, fn: Callable[..., Any], *args: Any, t_s: float | None = None) -> Any:
        """The one place FMI statuses are checked: > fmi2Warning becomes FmiCallError."""
        try:
            return fn(*args)
        except FMICallException as exc:
            self.state = "fatal" if exc.status >= 4 else "error"
            raise FmiCallError(component=self.name, function=exc.function, status=exc.status,
                               messages=list(self.messages), time_s=t_s) from exc

    def instantiate(self) -> None:
        try:
            self.fmu.instantiate(callbacks=_callbacks(), loggingOn=True)
        except Exception as exc:  # fmpy raises a plain Exception when no instance is returned
            if self.fmu.component:
                raise
            raise FmiCallError(component=self.name, function="fmi2Instantiate", status=-1,
                               messages=list(self.messages)) from exc
        # loggingOn alone forwards every category; fmi2SetDebugLogging with a category list
        # would filter pythonfmu's uncategorised fatal message out.
        self.state = "instantiated"

    def set_parameters(self) -> None:
        for name, value in self.comp.parameters.items():
            var = self.comp.interface.variables[name]
            self.set_values(var.type, [var.value_reference], [value])

    def setup(self, stop_time_s: float) -> None:
        self._call("fmi2SetupExperiment", self.fmu.setupExperiment, None, 0.0, stop_time_s)
        self._call("fmi2EnterInitializationMode", self.fmu.enterInitializationMode)
        self.state = "initializing"

    def exit_initialization(self) -> None:
        self._call("fmi2ExitInitializationMode", self.fmu.exitInitializationMode)
        self.state = "initialized"

    def do_step(self, t_s: float, dt: float) -> None:
        self._call("fmi2DoStep", self.fmu.doStep, t_s, dt, t_s=t_s)

    def get_values(self, typ: str, vrs: list[int]) -> list[Any]:
        getter = {"Real": self.fmu.getReal, "Integer": self.fmu.getInteger,
                  "Enumeration": self.fmu.getInteger, "Boolean": self.fmu.getBoolean,
                  "String": self.fmu.getString}[typ]
        values = self._call(f"fmi2Get{typ}", getter, vrs)
        if typ == "String":  # fmpy hands back the C strings as bytes (None for NULL)
            return [v.decode("utf-8", "replace") if v is not None else "" for v in values]
        return values

    def reader(self, typ: str, vrs: list[int]) -> Callable[[], list[Any]]:
        """A getter for ``vrs`` on buffers allocated once (call after instantiate).

        fmpy's getReal builds two ctypes arrays and a list per call; for the controller's 121
        outputs that is ~22 us and a dozen allocations per step, against ~10 us here.
        """
        if typ not in _CTYPE:
            return lambda: self.get_values(typ, vrs)
        n = len(vrs)
        vr = (fmi2ValueReference * n)(*vrs)
        buf = (_CTYPE[typ] * n)()
        name = "fmi2GetInteger" if typ == "Enumeration" else f"fmi2Get{typ}"
        fn, component, call = getattr(self.fmu, name), self.fmu.component, self._call

        def get() -> list[Any]:
            call(name, fn, component, vr, n, buf)
            return buf[:]
        return get

    def writer(self, typ: str, vrs: list[int]) -> Callable[[Sequence[Any]], None]:
        """A setter for ``vrs`` on buffers allocated once (call after instantiate)."""
        if typ not in _CTYPE:
            return lambda values: self.set_values(typ, vrs, list(values))
        n = len(vrs)
        vr = (fmi2ValueReference * n)(*vrs)
        buf = (_CTYPE[typ] * n)()
        name = "fmi2SetInteger" if typ == "Enumeration" else f"fmi2Set{typ}"
        fn, component, call = getattr(self.fmu, name), self.fmu.component, self._call

        def put(values: Sequence[Any]) -> None:
            buf[:] = values
            call(name, fn, component, vr, n, buf)
        return put

    def set_values(self, typ: str, vrs: list[int], values: list[Any]) -> None:
        setter = {"Real": self.fmu.setReal, "Integer": self.fmu.setInteger,
                  "Enumeration": self.fmu.setInteger, "Boolean": self.fmu.setBoolean,
                  "String": self.fmu.setString}[typ]
        if typ == "String":
            values = [str(v) for v in values]  # fmpy's setString encodes to UTF-8 itself
        self._call(f"fmi2Set{typ}", setter, vrs, values)

    def terminate(self) -> None:
        self._call("fmi2Terminate", self.fmu.terminate)
        self.state = "terminated"

    def release(self) -> None:
        """Terminate if needed; free the instance unless it is a pythonfmu FMU; never unload.

        pythonfmu 0.7.0's fmi2FreeInstance releases Python references it does not own: after it,
        a later garbage collection in the same process segfaults (3 of 6 test sessions that ran
        five short runs crashed; 0 of 8 without the free). So pythonfmu instances are terminated
        and kept until the process ends (a few objects per run; long sweeps should run each
        co-simulation in a child, see :mod:`cosim.isolation`). Libraries are never unloaded:
        fmpy's ``freeInstance()`` would also dlclose, and code that Python objects still point
        into must stay mapped. The CLI ends with os._exit (see cosim.cli).
        """
        if self.state in ("loaded", "freed", "kept"):
            return
        if self.state in ("initializing", "initialized"):
            try:
                self.fmu.terminate()
            except FMICallException as exc:  # already failing: keep the first error
                log.warning("%s: fmi2Terminate during cleanup failed: %s", self.name, exc)
        if self.comp.interface.generation_tool.startswith("PythonFMU"):
            self.state = "kept"  # see the docstring: freeing corrupts the shared interpreter
            return
        self.fmu.fmi2FreeInstance(self.fmu.component)
        self.fmu.component = None
        self.state = "freed"


class _ScheduleUnit:
    """A schedule behind the same small interface (outputs only)."""

    def __init__(self, comp: ScheduleComponent) -> None:
        self.name = comp.name
        self.schedule = Schedule(comp.table)
        self._now: list[float] = self.schedule.at(0.0)

    def read_all(self) -> list[float]:
        return self._now

    def do_step(self, t_s: float, dt: float, next_t_s: float) -> None:
        self._now = self.schedule.at(next_t_s)


# --- the run -------------------------------------------------------------------------------------

#: A connection's value before its first exchange in a Jacobi run, by FMI type.
_ZERO = {"Real": 0.0, "Integer": 0, "Enumeration": 0, "Boolean": False, "String": ""}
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


class _Supervision:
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


def columns_of(system: SystemConfig) -> tuple[Column, ...]:
    """Every output of every component, in step order: the logged columns."""
    cols = []
    for comp in system.components:
        for v in outputs_of(comp):
            cols.append(Column(component=comp.name, variable=v.name, unit=v.unit or "1", type=v.type))
    return tuple(cols)


def _check_bundles(system: SystemConfig) -> list[tuple[str, Any]]:
    manifests = []
    for comp in system.components:
        if isinstance(comp, FmuComponent):
            man = read_bundle_manifest(comp.fmu)
            if man is None:
                log.info("%s: %s has no bundle manifest; shared-module check skipped", comp.name, comp.fmu)
            else:
                manifests.append((comp.name, man))
    check_bundle_conflicts(manifests, _PROCESS_BUNDLES)
    return manifests


def _picker(slots: list[int]) -> Callable[[Sequence[Any]], Sequence[Any]]:
    """``source -> the values at slots`` (a tuple), one C-level call per step."""
    if len(slots) == 1:
        only = slots[0]
        return lambda source: (source[only],)
    return operator.itemgetter(*slots)


def _contiguous(slots: list[int]) -> slice | None:
    return slice(slots[0], slots[-1] + 1) if slots == list(range(slots[0], slots[0] + len(slots))) else None


class _Exchange:
    """The per-step data movement of one unit, bound once after instantiation (no per-step lookups)."""

    def __init__(self, unit: Any, out_plan: _Plan, in_plan: _Plan) -> None:
        self.reads: list[tuple[Callable[[], list[Any]], list[int], slice | None]] = []
        self.writes: list[tuple[Callable[[Sequence[Any]], None], Callable[[Sequence[Any]], Sequence[Any]]]] = []
        if isinstance(unit, _ScheduleUnit):
            slots = out_plan.groups.get("Real", ([], []))[1]
            if slots:
                self.reads.append((unit.read_all, slots, _contiguous(slots)))
            return
        for typ, (vrs, slots) in out_plan.groups.items():
            self.reads.append((unit.reader(typ, vrs), slots, _contiguous(slots)))
        for typ, (vrs, slots) in in_plan.groups.items():
            self.writes.append((unit.writer(typ, vrs), _picker(slots)))

    def read(self, values: list[Any]) -> None:
        for get, slots, where in self.reads:
            got = get()
            if where is not None:
                values[where] = got
            else:
                for s, v in zip(slots, got):
                    values[s] = v

    def write(self, source: Sequence[Any]) -> None:
        for put, pick in self.writes:
            put(pick(source))


def run_system(system: SystemConfig, out_dir: Path, *, observers: Sequence[Observer] = (),
               progress: bool = False, inject_stall: StallInjection | None = None,
               fault_grace_s: float = FAULT_GRACE_S, realtime_priority: bool = True,
               realtime_api: Any = None) -> RunResult:
    """Run ``system`` to its stop time (or its stop condition), writing ``out_dir/trajectory.csv``
    and ``out_dir/run.json``.

    Real-time runs step inside a :class:`cosim.realtime.RealtimeSection` (gc frozen and
    disabled, young collections only in slack time, priority raised if the OS allows; all
    restored on every exit path). The pacer's lateness is taken when the components have
    stepped; the observers (the CSV row) run after it, in the step's slack.

    Supervised stop: a component with an Integer output ``fault`` that turns nonzero makes the
    master record it (with the String output ``fault_reason``), keep stepping until that
    component's Boolean output ``halted`` is true or ``fault_grace_s`` have passed (the stop
    condition and the stop time no longer end the run meanwhile), then fail the run with
    :class:`SupervisedStop`: status ``failed: supervised stop: <reason>``, CSV complete.

    Args:
        system: a loaded configuration (:func:`cosim.system.load_system`).
        out_dir: created if missing.
        observers: called after the built-in CSV log and status file, in this order.
        progress: show a tqdm bar on stderr (only when stderr is a terminal).
        inject_stall: make the loop stall periodically (soak tests), counted in run.json.
        fault_grace_s: see above (:data:`FAULT_GRACE_S`).
        realtime_priority: try to raise the scheduling priority in a real-time run.
        realtime_api: a :class:`cosim.realtime.OsApi` replacing the OS calls (tests).

    Returns:
        The :class:`RunResult` of a completed run.

    Raises:
        RunFailed: the run stopped early (an FMI call failed, an observer raised, a supervised
            stop); ``result`` says how far it got, ``__cause__`` is the original error. run.json
            says ``"failed: ..."`` and the CSV keeps every row written.
        BundleConflictError: two FMUs carry different code under one module name.
        ConfigError: ``inject_stall`` does not fit the step.
    """
    from cosim.realtime import RealtimeSection
    from cosim.run_log import CsvLog, ProgressBar, RunStatusFile

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path, json_path = out_dir / TRAJECTORY_CSV, out_dir / RUN_JSON
    exp = system.experiment
    n, dt = exp.n_steps, exp.step_s
    stall_every = inject_stall.period_steps(dt) if inject_stall is not None else 0
    stalls = {"duration_s": inject_stall.duration_s, "period_s": inject_stall.period_s, "count": 0,
              "slept_s": 0.0} if inject_stall is not None else None
    columns = columns_of(system)
    info = RunInfo(system=system, columns=columns, n_steps=n, step_s=dt, out_dir=out_dir)
    all_obs: list[Observer] = [RunStatusFile(json_path), _RunExtras(json_path), CsvLog(csv_path)]
    section = RealtimeSection(priority=realtime_priority, api=realtime_api) if system.realtime else None
    pacer = (Pacer(dt, exp.overrun, capacity=n, on_slack=section.collect_young)
             if section is not None else None)
    if progress:
        all_obs.append(ProgressBar())
    all_obs.extend(observers)

    slot = {(c.component, c.variable): i for i, c in enumerate(columns)}
    values: list[Any] = [0.0] * len(columns)
    stop = exp.stop_when
    stop_slot = slot[(stop.component, stop.variable)] if stop is not None else -1
    supervision = _Supervision(system, slot, fault_grace_s)
    stop_reason = "stop time reached"
    steps_done = 0
    started = time.perf_counter()
    manifests = _check_bundles(system)

    def pacing() -> PacingStats | None:
        if pacer is None or section is None:
            return None
        rep = section.report()
        return pacer.stats(gc=rep["gc"], priority=rep["priority"])

    try:
        for ob in all_obs:
            ob.on_start(info)
        with contextlib.ExitStack() as stack:
            units: list[Any] = []
            out_plans: list[_Plan] = []
            in_plans: list[_Plan] = []
            for comp in system.components:
                outp, inp = _Plan(), _Plan()
                for v in outputs_of(comp):
                    outp.add(v.type, v.value_reference, slot[(comp.name, v.name)])
                for con in system.connections:
                    if con.target.component == comp.name:
                        var = comp.interface.variables[con.target.variable]  # type: ignore[union-attr]
                        inp.add(var.type, var.value_reference,
                                slot[(con.source.component, con.source.variable)])
                out_plans.append(outp)
                in_plans.append(inp)
                units.append(_FmuUnit(comp, stack) if isinstance(comp, FmuComponent) else _ScheduleUnit(comp))

            fmu_idx = [i for i, u in enumerate(units) if isinstance(u, _FmuUnit)]
            for i in fmu_idx:
                units[i].instantiate()
            for comp_name, man in manifests:
                for module, digest in man.modules.items():
                    _PROCESS_BUNDLES.setdefault(module, (digest, f"{man.model_identifier}.fmu (loaded earlier)"))
            xch = [_Exchange(u, out_plans[i], in_plans[i]) for i, u in enumerate(units)]
            for i in fmu_idx:
                units[i].set_parameters()
                units[i].setup(exp.stop_time_s)
            for x in xch:
                x.read(values)
            jacobi = exp.coupling == "jacobi"
            for i, unit in enumerate(units):
                if isinstance(unit, _FmuUnit):
                    if not jacobi:
                        xch[i].write(values)
                    unit.exit_initialization()
                xch[i].read(values)
            # Jacobi: the values the units step on, exchanged after every step; before the first,
            # zero, or the outputs of initialization when they are handed over (exchange_after_init).
            if not jacobi:
                exchanged = values
            else:
                exchanged = list(values) if exp.exchange_after_init else [_ZERO[c.type] for c in columns]
            # (unit.step, exchange, is_fmu) once, so the loop does no isinstance or dict lookups
            steppers = [(u.do_step, xch[i], isinstance(u, _FmuUnit)) for i, u in enumerate(units)]

            for ob in all_obs:
                ob.on_step(0, 0.0, values)
            with contextlib.ExitStack() as hot:
                if section is not None:
                    hot.enter_context(section)
                if pacer is not None:
                    pacer.start()
                for k in range(n):
                    t_k, t_next = k * dt, (k + 1) * dt
                    if pacer is not None:
                        pacer.wait(k)
                    if stall_every and k and k % stall_every == 0:
                        assert stalls is not None and inject_stall is not None
                        t_stall = time.monotonic()
                        time.sleep(inject_stall.duration_s)  # the injected fault itself
                        stalls["count"] += 1
                        stalls["slept_s"] += time.monotonic() - t_stall
                    for step, x, is_fmu in steppers:
                        if is_fmu:
                            x.write(exchanged)
                            step(t_k, dt)
                        else:
                            step(t_k, dt, t_next)
                        x.read(values)
                    if jacobi:
                        exchanged[:] = values
                    ended = pacer.now() if pacer is not None else 0.0
                    steps_done = k + 1
                    for ob in all_obs:
                        ob.on_step(k + 1, t_next, values)
                    if pacer is not None:
                        pacer.finished(k, ended)
                    if supervision.watch and supervision.check(values, t_next):
                        break
                    if supervision.record is None and stop is not None and stop.holds(values[stop_slot]):
                        stop_reason = f"stop_when {stop} met at t = {t_next:.6g} s (step {k + 1} of {n})"
                        break
            if supervision.record is not None:
                raise supervision.error()
            for i in fmu_idx:
                units[i].terminate()
    except BaseException as exc:  # noqa: B036 - every exit path must mark the run failed
        if isinstance(exc, SupervisedStop):
            reason = f"supervised stop: {exc.record['reason']}"
        elif isinstance(exc, KeyboardInterrupt):
            reason = "interrupted"
        else:
            reason = f"{type(exc).__name__}: {exc}"
        result = _result(f"failed: {reason}", out_dir, csv_path, json_path, steps_done, exp, started,
                         error=str(exc), pacing=pacing(), supervised_stop=supervision.record,
                         injected_stalls=_rounded(stalls))
        _end_all(all_obs, result)
        if isinstance(exc, Exception):
            raise RunFailed(f"run of {system.path} failed after {steps_done} of {n} steps: {reason}",
                            result) from exc
        raise
    result = _result("completed", out_dir, csv_path, json_path, steps_done, exp, started,
                     stop_reason=stop_reason, pacing=pacing(), injected_stalls=_rounded(stalls))
    _end_all(all_obs, result)
    return result


def _rounded(stalls: dict[str, Any] | None) -> dict[str, Any] | None:
    return None if stalls is None else {**stalls, "slept_s": round(stalls["slept_s"], 6)}


def _result(status: str, out_dir: Path, csv_path: Path, json_path: Path, steps: int, exp: Any,
            started: float, error: str | None = None, stop_reason: str | None = None,
            pacing: PacingStats | None = None, supervised_stop: dict[str, Any] | None = None,
            injected_stalls: dict[str, Any] | None = None) -> RunResult:
    return RunResult(status=status, out_dir=out_dir, csv_path=csv_path, run_json_path=json_path,
                     steps=steps, n_steps=exp.n_steps, step_s=exp.step_s, stop_time_s=exp.stop_time_s,
                     wall_time_s=time.perf_counter() - started, error=error, stop_reason=stop_reason,
                     pacing=pacing, supervised_stop=supervised_stop, injected_stalls=injected_stalls)


def _end_all(observers: Sequence[Observer], result: RunResult) -> None:
    """Call every observer's on_end; one that fails is logged and does not stop the others."""
    for ob in observers:
        try:
            ob.on_end(result)
        except Exception:  # the run's own outcome is already decided; report and go on
            log.exception("observer %r failed in on_end", ob)


__all__ = ["Column", "CosimError", "FAULT_GRACE_S", "Observer", "OverrunError", "Pacer", "PacingStats", "RUN_JSON",
           "RunInfo", "RunResult", "StallInjection", "SupervisedStop", "TRAJECTORY_CSV", "columns_of", "run_system"]
