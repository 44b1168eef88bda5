"""Failing ``exitInitializationMode`` or ``doStep`` of a Python slave without crashing the importer.

Used by the three wrappers (plant, controller, HIL adapter) to reject invalid parameters or an
unreachable robot at initialization, so the importer's ``fmi2ExitInitializationMode`` fails, and
to fail a step with fmi2Error (:func:`fail_step`: a refused step, :mod:`plant_models.fixed_step`;
the HIL adapter's watchdog trip). A slave's ``do_step`` returning False is fmi2Discard under both
libraries ("computed successfully only a subinterval", which none of ours does), so a step fails
by raising, as an initialization does.

Which native library runs the slave decides how (``resources/bundle.json``, ``native_library``):

- **Ours** (``cosim/packaging/fmu_binary/fmi2_pyslave.c``, what ``cosim build`` puts in the FMU): an
  exception makes the call return **fmi2Error**, the queued messages are flushed first and the
  exception's message is logged with status error; nothing is released twice. The exception is
  simply raised.
- **pythonfmu 0.7.0's** (an FMU built without a C compiler): the workaround below.

What pythonfmu 0.7.0's native wrapper does (``src/pythonfmu/PySlaveInstance.cpp``, ``fmi2.cpp``):

- Every Python exception becomes ``fatal_error`` in ``handle_py_exception``, which
  ``fmi2ExitInitializationMode`` returns as **fmi2Fatal**. fmi2Error is unreachable from Python
  (only a C++ exception other than ``fatal_error`` gives it). The message the importer gets (with
  logging on) is ``"Fatal py exception encountered: [exitInitializationMode] ..."`` followed by
  ``repr(exception)``, passed to the logger callback as a printf format string.
- ``handle_py_exception`` first calls ``cleanPyObject()``: it flushes the log queue while the
  exception is still pending (the flush's C-API calls clear it: the message degrades to
  "unknown error" whenever something was logged before the raise), then ``Py_XDECREF``\\ s the
  slave class, the slave instance and its log queue **without clearing the pointers**.
  ``fmi2FreeInstance`` later runs the destructor, which calls ``cleanPyObject()`` again: a second
  DECREF of three objects pythonfmu owns one reference to each, the instance already freed.
  Measured with fmpy (10 runs each, a probe FMU): a raise, logged before or not, then
  ``fmi2FreeInstance`` (with or without ``fmi2Terminate``) ended the process with SIGSEGV in
  10 of 10 runs; without ``fmi2FreeInstance`` it exited 0.

So :func:`reject_initialization` takes one extra reference to each of the three objects before
it raises, which is exactly the reference the first DECREF drops: the pointers stay valid until
the destructor's DECREF frees them once. Measured the same way: exit 0 in 30 of 30 runs each
without a free, with ``fmi2FreeInstance`` and with ``fmi2Terminate`` + ``fmi2FreeInstance``. It
also moves every message still queued into the exception's text (nothing is flushed with the
exception pending, so the message survives) and gives the exception a ``repr`` that is the plain
message, '%' doubled for the printf-style logger. Were the double DECREF fixed in a later
pythonfmu, the extra references would leak three objects of a failed instance, nothing worse.
"""

from __future__ import annotations

import ctypes
import json
from pathlib import Path
from typing import Any, NoReturn

from pythonfmu.enums import Fmi2Status

from plant_models.fixed_step import StepRefusal


class InitializationRejected(Exception):
    """Raised out of ``exit_initialization_mode``: our library logs its message (no traceback:
    ``fmi_plain_message``) with fmi2Error; pythonfmu's reports ``repr`` of it with fmi2Fatal."""

    fmi_plain_message = True

    def __repr__(self) -> str:
        return str(self)


class StepFailed(InitializationRejected):
    """Raised out of ``do_step``: fmi2Error with our library (logged as ``do_step: <message>``),
    fmi2Fatal with pythonfmu's, as :class:`InitializationRejected`."""


def runs_on_pythonfmu_library(slave: Any) -> bool:
    """True unless the slave's FMU says it carries our native library (``bundle.json``)."""
    try:
        manifest = json.loads((Path(str(slave.resources)) / "bundle.json").read_text())
    except (OSError, ValueError, TypeError):
        return True  # no manifest: built elsewhere, assume the stock library
    return not str(manifest.get("native_library", "pythonfmu")).startswith("fmi2_pyslave")


def reject_initialization(slave: Any, message: str) -> NoReturn:
    """Fail ``exitInitializationMode`` with ``message`` (fmi2Error with our native library,
    fmi2Fatal with pythonfmu's; see the module docstring).

    ``slave`` is the pythonfmu ``Fmi2Slave`` whose ``exit_initialization_mode`` is running; call
    this as that method's last act. Under pythonfmu's library, messages it queued with ``log``
    before are appended to the exception's text (they would otherwise erase it).

    Raises:
        InitializationRejected: always.
    """
    _raise_safely(slave, InitializationRejected, message)


def fail_step(slave: Any, message: str) -> NoReturn:
    """Fail ``doStep`` with ``message``: fmi2Error with our native library, fmi2Fatal with
    pythonfmu's; made safe for the instance's later fmi2FreeInstance as :func:`reject_initialization`.

    Raises:
        StepFailed: always.
    """
    _raise_safely(slave, StepFailed, message)


def refused_step(slave: Any, refusal: StepRefusal) -> bool:
    """What ``do_step`` does with a :func:`~plant_models.fixed_step.refuse_step` verdict: a no-op
    step is logged at status ok and taken (True); any other fails the call (fmi2Error).

    Raises:
        StepFailed: the step is refused.
    """
    if refusal.taken:
        slave.log(refusal.message, Fmi2Status.ok)
        return True
    fail_step(slave, refusal.message)


def _raise_safely(slave: Any, kind: type[InitializationRejected], message: str) -> NoReturn:
    """Raise ``kind(message)``, under pythonfmu's library with the extra references and the queued
    messages moved into the text (the module docstring says why)."""
    if not runs_on_pythonfmu_library(slave):
        raise kind(message)
    queue = slave.log_queue
    earlier = [str(entry.msg) for entry in queue]  # already '%'-escaped by the wrappers' log()
    del queue[:]  # the same list object: pythonfmu holds a pointer to it
    text = message.replace("%", "%%") + (f" (logged before: {' | '.join(earlier)})" if earlier else "")
    for obj in (slave, type(slave), queue):
        ctypes.pythonapi.Py_IncRef(ctypes.py_object(obj))
    raise kind(text)
