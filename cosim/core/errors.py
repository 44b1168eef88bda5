"""Exceptions of the co-simulation package.

Configuration mistakes are ``ValueError`` subclasses (they are bad values); failures while
building or running FMUs are :class:`CosimError` subclasses that carry the component and the
FMU's own log messages. The CLI turns them into exit codes.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Sequence

if TYPE_CHECKING:  # only for annotations: records (via system) import this module
    from cosim.core.records import RunResult


class CosimError(Exception):
    """Base of every error raised by :mod:`cosim`."""


class ConfigError(CosimError, ValueError):
    """A system configuration (TOML file, ``--set`` override, dataclass field) is invalid.

    The message names the file or parameter, the offending value and what was expected.
    """


class BuildError(CosimError):
    """Building or post-processing an FMU failed."""


class BundleConflictError(CosimError):
    """Two FMUs (or an FMU and this process) carry different code under one module name.

    Every pythonfmu FMU loaded into a process shares one interpreter and one ``sys.modules``: the
    first copy of a module name that is imported wins and every later FMU silently runs it. The
    master refuses such a combination instead of running the wrong code.
    """


class FmiCallError(CosimError):
    """An FMI call of one component returned a status worse than fmi2Warning.

    Attributes:
        component: the component (instance) name from the system configuration.
        function: the FMI function, e.g. ``"fmi2DoStep"``.
        status: the FMI status code (2 discard, 3 error, 4 fatal), or -1 when the call returned
            no status (a failed fmi2Instantiate).
        messages: the FMU's log messages collected through the logger callback.
    """

    def __init__(self, *, component: str, function: str, status: int, messages: Sequence[str],
                 time_s: float | None = None) -> None:
        labels = {2: "discard", 3: "error", 4: "fatal", -1: "no instance"}
        where = f" at t = {time_s!r} s" if time_s is not None else ""
        text = f"component {component!r}: {function}{where} returned {labels.get(status, status)}"
        if messages:
            text += "; FMU log:\n  " + "\n  ".join(messages)
        else:
            text += " (the FMU logged nothing)"
        super().__init__(text)
        self.component = component
        self.function = function
        self.status = status
        self.messages = tuple(messages)
        self.time_s = time_s


class RunFailed(CosimError):
    """A co-simulation run stopped before its stop time.

    ``result`` holds what was written (paths, steps done, status ``"failed: ..."``); the
    original exception is ``__cause__``.
    """

    def __init__(self, message: str, result: "RunResult") -> None:
        super().__init__(message)
        self.result = result

    def __reduce__(self):  # picklable (a run in a child process sends it back): both arguments
        return (type(self), (self.args[0], self.result))


class HostError(CosimError):
    """The C importer (:mod:`cosim.tools.c_host`) could not be built or run, or a check could not start."""
