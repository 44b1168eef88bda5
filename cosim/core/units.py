"""The units a run steps: an FMU behind the thin FMI boundary (:class:`FmuUnit`: every call's
status checked in one place), a schedule (:class:`ScheduleUnit`), and the per-step data movement
between them and the run's value cache (:class:`Exchange`, on ctypes buffers allocated once).

FMU log messages: fmpy's native logger proxy keeps one Python logger per process, so every
instance shares one callback struct and messages are routed to their unit by instance name
(:data:`LOG_ROUTES`)."""

from __future__ import annotations

import collections
import contextlib
import logging
import operator
import tempfile
from ctypes import byref
from typing import Any, Callable, Sequence

from fmpy import extract
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (FMU2Slave, fmi2Boolean, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, fmi2Integer, fmi2Real, fmi2ValueReference)

from cosim.core.errors import FmiCallError
from cosim.core.schedule import Schedule
from cosim.core.system_records import FmuComponent, ScheduleComponent

log = logging.getLogger(__name__)


_FMI_LABELS = ["OK", "WARNING", "DISCARD", "ERROR", "FATAL", "PENDING"]


_MESSAGES_KEPT = 200


#: ctypes element per FMI type for the preallocated exchange buffers (Strings go through fmpy).
_CTYPE = {"Real": fmi2Real, "Integer": fmi2Integer, "Enumeration": fmi2Integer, "Boolean": fmi2Boolean}


# --- FMU log messages ----------------------------------------------------------------------------
# fmpy's native logger proxy (which formats the variadic message) keeps one Python logger per
# process, so every FMU instance shares one callback struct and messages are routed to their
# component by instance name (the component name, unique in a system).
LOG_ROUTES: dict[str, "FmuUnit"] = {}


_CALLBACKS: list[fmi2CallbackFunctions] = []  # created once, kept alive for the process


def _route_log(_env: Any, instance: bytes | None, status: int, _category: bytes | None,
               message: bytes | None) -> None:
    name = (instance or b"").decode("utf-8", "replace")
    text = (message or b"").decode("utf-8", "replace")
    unit = LOG_ROUTES.get(name)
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


class SlotPlan:
    """Value references grouped by FMI type with the cache slots they read from / write to (and,
    for an FMI 3.0 array's element, its place in the array: :attr:`elements`)."""

    def __init__(self) -> None:
        self.groups: dict[str, tuple[list[int], list[int]]] = {}
        self.elements: dict[str, list[int]] = {}

    def add(self, typ: str, vr: int, slot: int, element: int = 0) -> None:
        vrs, slots = self.groups.setdefault(typ, ([], []))
        vrs.append(vr)
        slots.append(slot)
        self.elements.setdefault(typ, []).append(element)


class FmuUnit:
    """One FMU instance behind the thin FMI boundary; every call goes through :meth:`_call`."""

    #: The FMI functions' prefix in the names the errors report.
    PREFIX = "fmi2"

    def __init__(self, comp: FmuComponent, stack: contextlib.ExitStack) -> None:
        self.name = comp.name
        self.comp = comp
        self.messages: collections.deque[str] = collections.deque(maxlen=_MESSAGES_KEPT)
        self.state = "loaded"  # -> instantiated -> initializing -> initialized -> terminated | error | fatal
        unzip = stack.enter_context(tempfile.TemporaryDirectory(prefix=f"cosim_{comp.name}_"))
        extract(str(comp.fmu), unzipdir=unzip)
        self.fmu = self._load(unzip)
        # ExitStack unwinds last-in first-out: release (which may terminate, and the FMU log while
        # doing so) runs before the log route goes, so those messages still reach this component.
        LOG_ROUTES[comp.name] = self
        stack.callback(LOG_ROUTES.pop, comp.name, None)
        stack.callback(self.release)

    def _load(self, unzip: str) -> Any:
        iface = self.comp.interface
        return FMU2Slave(guid=iface.guid, unzipDirectory=unzip, modelIdentifier=iface.model_identifier,
                         instanceName=self.name)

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
        # loggingOn alone forwards every category; fmi2SetDebugLogging with a category list
        # would filter pythonfmu's uncategorised fatal message out.
        self._instantiate("fmi2Instantiate", lambda: self.fmu.instantiate(callbacks=_callbacks(), loggingOn=True))

    def _instantiate(self, function: str, call: Callable[[], object]) -> None:
        """Run ``call`` (fmpy's instantiate); no instance returned is FmiCallError naming ``function``."""
        try:
            call()
        except Exception as exc:  # fmpy raises a plain Exception when no instance is returned
            if self.fmu.component:
                raise
            raise FmiCallError(component=self.name, function=function, status=-1,
                               messages=list(self.messages)) from exc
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
        self._call(f"{self.PREFIX}ExitInitializationMode", self.fmu.exitInitializationMode)
        self.state = "initialized"

    def do_step(self, t_s: float, dt: float) -> None:
        self._call(f"{self.PREFIX}DoStep", self.fmu.doStep, t_s, dt, t_s=t_s)

    def get_values(self, typ: str, vrs: list[int]) -> list[Any]:
        getter = {"Real": self.fmu.getReal, "Integer": self.fmu.getInteger,
                  "Enumeration": self.fmu.getInteger, "Boolean": self.fmu.getBoolean,
                  "String": self.fmu.getString}[typ]
        values = self._call(f"fmi2Get{typ}", getter, vrs)
        if typ == "String":  # fmpy hands back the C strings as bytes (None for NULL)
            return [v.decode("utf-8", "replace") if v is not None else "" for v in values]
        return values

    def reader(self, typ: str, vrs: list[int], elements: Sequence[int] = ()) -> Callable[[], list[Any]]:
        """A getter for ``vrs`` on buffers allocated once (call after instantiate; ``elements``: FMI 3.0's).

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

    def writer(self, typ: str, vrs: list[int], elements: Sequence[int] = ()) -> Callable[[Sequence[Any]], None]:
        """A setter for ``vrs`` on buffers allocated once (call after instantiate; ``elements``: FMI 3.0's)."""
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
        self._call(f"{self.PREFIX}Terminate", self.fmu.terminate)
        self.state = "terminated"

    def release(self) -> None:
        """Terminate if needed; free the instance unless it is a pythonfmu FMU; never unload.

        pythonfmu 0.7.0's fmi2FreeInstance releases Python references it does not own: after it,
        a later garbage collection in the same process segfaults (3 of 6 test sessions that ran
        five short runs crashed; 0 of 8 without the free). So pythonfmu instances are terminated
        and kept until the process ends (a few objects per run; long sweeps should run each
        co-simulation in a child, see :mod:`cosim.core.isolation`). Libraries are never unloaded:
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


class ScheduleUnit:
    """A schedule behind the same small interface (outputs only)."""

    def __init__(self, comp: ScheduleComponent) -> None:
        self.name = comp.name
        self.schedule = Schedule(comp.table)
        self._now: list[float] = self.schedule.at(0.0)

    def read_all(self) -> list[float]:
        return self._now

    def do_step(self, t_s: float, dt: float, next_t_s: float) -> None:
        self._now = self.schedule.at(next_t_s)


def _picker(slots: list[int]) -> Callable[[Sequence[Any]], Sequence[Any]]:
    """``source -> the values at slots`` (a tuple), one C-level call per step."""
    if len(slots) == 1:
        only = slots[0]
        return lambda source: (source[only],)
    return operator.itemgetter(*slots)


def _contiguous(slots: list[int]) -> slice | None:
    return slice(slots[0], slots[-1] + 1) if slots == list(range(slots[0], slots[0] + len(slots))) else None


class Exchange:
    """The per-step data movement of one unit, bound once after instantiation (no per-step lookups)."""

    def __init__(self, unit: Any, out_plan: SlotPlan, in_plan: SlotPlan) -> None:
        self.reads: list[tuple[Callable[[], list[Any]], list[int], slice | None]] = []
        self.writes: list[tuple[Callable[[Sequence[Any]], None], Callable[[Sequence[Any]], Sequence[Any]]]] = []
        if isinstance(unit, ScheduleUnit):
            slots = out_plan.groups.get("Real", ([], []))[1]
            if slots:
                self.reads.append((unit.read_all, slots, _contiguous(slots)))
            return
        for typ, (vrs, slots) in out_plan.groups.items():
            self.reads.append((unit.reader(typ, vrs, out_plan.elements[typ]), slots, _contiguous(slots)))
        for typ, (vrs, slots) in in_plan.groups.items():
            self.writes.append((unit.writer(typ, vrs, in_plan.elements[typ]), _picker(slots)))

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

