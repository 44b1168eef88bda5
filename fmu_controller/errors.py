"""Exceptions of the fmu_controller package: one flat list of small classes.

Configuration and programming mistakes are exceptions; a solver that does not converge is a status,
not an exception. Every class that reports a bad value derives from ValueError, so callers that only
know "bad input" can catch that.
"""

from __future__ import annotations


class ControllerError(Exception):
    """Base of every exception raised by fmu_controller."""


class TorqueModelFileError(ControllerError, ValueError):
    """A torque-model file is missing, truncated, or holds wrong keys, shapes or values.

    The message names the file and what is wrong with it.
    """


class TorqueModelInputError(ControllerError, ValueError):
    """Arrays given to a torque model have the wrong shape (or a network has inconsistent weights)."""


class TrainingDataError(ControllerError, ValueError):
    """A training data set is missing, malformed, or holds non-finite values; names file and key."""


class TrainingConfigError(ControllerError, ValueError):
    """A training configuration field has a value outside its allowed range."""


class MpcConfigError(ControllerError, ValueError):
    """An MPC or supervisor configuration field is out of range; the message names the field, value and
    expectation.

    ``field``: the configuration field at fault, as data (None: no single field), so a caller that
    exposes the field under another name (the controller FMU's parameters) looks it up instead of
    parsing the message; ``index``: the entry of a per-motor field (None: the whole field).
    """

    def __init__(self, message: str, *, field: str | None = None, index: int | None = None) -> None:
        super().__init__(message)
        self.field = field
        self.index = index


class MpcBuildError(ControllerError, RuntimeError):
    """A casadi function or solver of the MPC could not be built (e.g. a plugin failed to load)."""


class MpcInputError(ControllerError, ValueError):
    """An array given to the MPC or the safety shield has the wrong shape."""
