"""TendonMpc.fmu: the paper's MPC as an FMI 2.0 co-simulation slave (thin pythonfmu wrapper).

Its step is the controller core in C (``fmu_controller/native``, the same as TendonMpcNative.fmu's),
through the binding of :mod:`fmu_controller.core_binding`. Nothing here decides anything: the
variables of :data:`fmu_controller.controller_spec.VARIABLES` are registered over the core's value
arrays, and each FMI call is the core's call of the same name, its messages forwarded to the FMU
log. The core decides what an FMI layer would (docs/pages/reference/fmus.md): a rejected
initialization, a refused or no-op step, the held command before the first step, the latched
supervised stop (one warning). A horizon the core was not built with is compiled on its first
use on a machine and handed to it (:mod:`fmu_controller.core_horizons`).

Lifecycle: ``__init__`` only registers variables (pythonfmu runs it at build, instantiate and
reset), over numpy arrays of their start values. ``exit_initialization_mode`` loads the core
library shipped in the FMU, creates a core instance, moves the values into it (the variables read
and write its arrays from then on) and initializes it: a rejection fails the call with fmi2Error
(fmi2Fatal under pythonfmu's native library; :func:`plant_models.fmi_failure.reject_initialization`
keeps it safe to free the instance), the message naming the parameter, its value and the
expectation, word for word TendonMpcNative.fmu's.
"""

from __future__ import annotations

import contextlib
import logging
from pathlib import Path
from typing import Iterator

import numpy as np
from pythonfmu import Boolean, Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real, String
from pythonfmu.enums import Fmi2Status

import fmu_controller
from fmu_controller.controller_spec import OUTPUT_START_VALUES, VARIABLES
from fmu_controller.core_binding import CoreInstance, CoreLibraryError, library_path, load_library
from fmu_controller.core_horizons import HorizonUnavailable, ensure_horizon
from plant_models.fmi_failure import fail_step, reject_initialization

#: The folder with the shipped torque model (torque_ann.npz), read when model_file is empty.
_PACKAGE = Path(fmu_controller.__file__).parent
_DATA = _PACKAGE / "data"
_ZERO = {"Real": 0.0, "Integer": 0, "Boolean": False, "String": ""}
_KINDS = {"Real": (Real, float), "Integer": (Integer, int), "Boolean": (Boolean, bool), "String": (String, str)}


def _slots() -> dict[str, tuple[str, int]]:
    """Each variable's (type, slot): its index among the variables of its type, in table order,
    as the core's table numbers them (the binding checks the library against this table)."""
    counts = {t: 0 for t in _ZERO}
    out = {}
    for v in VARIABLES:
        out[v.name] = (v.type, counts[v.type])
        counts[v.type] += 1
    return out


_SLOTS = _slots()
_COUNTS = {t: sum(1 for typ, _ in _SLOTS.values() if typ == t) for t in _ZERO}
#: Per value reference, the slot of a Real variable (-1: another type), and of a Real one may set
#: (-1 also for an output): get_real and set_real at once.
_REAL_SLOT = np.array([_SLOTS[v.name][1] if v.type == "Real" else -1 for v in VARIABLES])
_SETTABLE_REAL_SLOT = np.where([v.causality != "output" for v in VARIABLES], _REAL_SLOT, -1)


@contextlib.contextmanager
def _forwarded_to_fmu_log(slave: Fmi2Slave) -> Iterator[None]:
    """The controller package's log records (the notices of a horizon compiled on first use) also
    go to the FMU log, with status ok: an importer that shows FMU logs but not this interpreter's
    logging sees them there (the fmpy master of ``cosim run`` shows the logging itself, live, and
    keeps FMU log messages of status ok out of its output)."""
    handler = logging.Handler()
    handler.emit = lambda record: slave.log(record.getMessage(), Fmi2Status.ok)
    logger = logging.getLogger("fmu_controller")
    logger.addHandler(handler)
    try:
        yield
    finally:
        logger.removeHandler(handler)


def _slots_of(table: np.ndarray, vrs) -> np.ndarray | None:
    """``table``'s slots of the value references ``vrs``, or None if any is out of it or -1."""
    if not len(vrs) or max(vrs) >= len(table):
        return None
    slots = table[vrs]
    return None if (slots < 0).any() else slots


def _initial_value(variable) -> float | int | bool | str:
    """A variable's value before anyone sets or computes it: its start, else the wrapper's own, else 0."""
    if variable.start is not None:
        return variable.start
    return OUTPUT_START_VALUES.get(variable.name, _ZERO[variable.type])


class TendonMpc(Fmi2Slave):
    author = "tendon-mpc-cosim"
    description = "Nonlinear MPC (real-time iteration) for the Micro-IGES tendon-driven surgical tool"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._core: CoreInstance | None = None
        self._real = np.zeros(_COUNTS["Real"])
        self._integer = np.zeros(_COUNTS["Integer"], dtype=np.intc)
        self._boolean = np.zeros(_COUNTS["Boolean"], dtype=np.intc)
        self._strings = [""] * _COUNTS["String"]
        for v in VARIABLES:
            typ, slot = _SLOTS[v.name]
            value = _initial_value(v)
            if typ == "String":
                self._strings[slot] = str(value)
            else:
                getattr(self, f"_{typ.lower()}")[slot] = value
            self.register_variable(self._variable(v, typ, slot))

    def _variable(self, v, typ: str, slot: int) -> Real | Integer | Boolean | String:
        """The pythonfmu variable of ``v``, reading and writing slot ``slot`` of its type's array
        (looked up at each call: the arrays become the core's at initialization)."""
        kind, cast = _KINDS[typ]
        options = dict(causality=Fmi2Causality[v.causality], variability=Fmi2Variability[v.variability],
                       description=v.description)
        if typ == "String":
            options.update(getter=lambda: self._string(slot), start=v.start)
            setter = lambda value: self._set_string(slot, value)  # noqa: E731
        else:
            array = f"_{typ.lower()}"
            options["getter"] = lambda: cast(getattr(self, array)[slot])
            setter = lambda value: getattr(self, array).__setitem__(slot, value)  # noqa: E731
        if v.causality != "output":
            options["setter"] = setter
        return kind(v.name, **options)

    def _string(self, slot: int) -> str:
        return self._core.string(slot) if self._core is not None else self._strings[slot]

    def _set_string(self, slot: int, value: str) -> None:
        if self._core is not None:
            self._core.set_string(slot, str(value))
        else:
            self._strings[slot] = str(value)

    # The importer reads and writes the Reals every step: one numpy indexing for all of them (the
    # per-variable getters of Fmi2Slave cost about a microsecond each). Any value reference that
    # is not a Real goes the base class's way, which raises as pythonfmu does.
    def get_real(self, vrs):
        slots = _slots_of(_REAL_SLOT, vrs)
        return super().get_real(vrs) if slots is None else self._real[slots].tolist()

    def set_real(self, vrs, values):
        slots = _slots_of(_SETTABLE_REAL_SLOT, vrs)
        if slots is None:
            return super().set_real(vrs, values)
        self._real[slots] = values

    def log(self, msg, status=Fmi2Status.ok, category=None, debug=None):
        # FMI passes a log message as a printf format string (fmi2CallbackLogger): a bare '%' in
        # it (a path, "95%") would be read as a conversion by the importer, or crash it.
        super().log(str(msg).replace("%", "%%"), status, category, debug)

    def _attached_core(self) -> CoreInstance:
        """The core instance, created on first use with every value set so far moved into it."""
        if self._core is None:
            core = CoreInstance(load_library(self._library_path()), _DATA)
            core.reals[:] = self._real
            core.integers[:] = self._integer
            core.booleans[:] = self._boolean
            for slot, text in enumerate(self._strings):
                core.set_string(slot, text)
            self._core = core
            self._real, self._integer, self._boolean = core.reals, core.integers, core.booleans
        return self._core

    def _library_path(self) -> Path:
        """The core library this FMU ships (its resources hold a copy of this package), else this
        package's: the process may run another copy of ``fmu_controller`` than the FMU's (an
        identical one, which the master allows), whose folder has no library."""
        shipped = Path(str(self.resources)) / "fmu_controller" / library_path().relative_to(_PACKAGE)
        return shipped if shipped.is_file() else library_path()

    def _forwarded(self, status: int, messages: list[tuple[int, str]], method: str) -> str | None:
        """Log the core's messages; when the call failed, return the failure's message instead of
        logging it (it is raised: our native library logs it after the method's name again)."""
        failure = None
        for level, text in messages:
            if status >= 3 and level >= 3 and failure is None and text.startswith(f"{method}: "):
                failure = text[len(method) + 2:]
            else:
                self.log(text, Fmi2Status(min(level, 4)))
        if status >= 3 and failure is None:
            failure = f"the controller core's {method} failed with status {status}"
        return failure

    def exit_initialization_mode(self):
        try:
            core = self._attached_core()
        except (CoreLibraryError, MemoryError) as exc:  # the call fails (fmi2Error): see plant_models.fmi_failure
            reject_initialization(self, f"TendonMpc initialization rejected: {exc}")
        self._give_horizon(core)
        failure = self._forwarded(*core.exit_initialization(), "exit_initialization_mode")
        if failure is not None:
            reject_initialization(self, failure)

    def _give_horizon(self, core: CoreInstance) -> None:
        """A horizon the core was not built with: compiled (once per machine) and given to it. If it
        cannot be, the core rejects the horizon, naming those it has; the reason is logged first."""
        n = int(self._integer[_SLOTS["N"][1]])
        try:
            with _forwarded_to_fmu_log(self):  # the compile's notices, for an importer that shows FMU logs
                ensure_horizon(core, n)
        except (HorizonUnavailable, OSError) as exc:  # OSError: the cache folder cannot be written
            self.log(f"horizon N = {n}: {exc}" if isinstance(exc, OSError) else str(exc), Fmi2Status.warning)

    def do_step(self, current_time, step_size):
        try:
            core = self._attached_core()  # before an initialization: the core refuses the step
        except (CoreLibraryError, MemoryError) as exc:
            fail_step(self, f"TendonMpc initialization rejected: {exc}; step at t = {current_time!r} s refused")
        failure = self._forwarded(*core.do_step(current_time, step_size), "do_step")
        if failure is not None:
            fail_step(self, failure)
        return True
