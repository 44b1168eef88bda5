"""Exceptions of the HIL package (its own: :mod:`cosim.hil` imports nothing else of cosim).

Settings that are bad values are :class:`HilConfigError` (a ``ValueError``): the message names
the setting, its value and what was expected. Failures at run time (no answer, a plant that
would not start) are :class:`HilError` subclasses. Nothing a peer sends raises any of these:
a bad datagram is dropped and counted (see :mod:`cosim.hil.protocol`).
"""

from __future__ import annotations


class HilError(Exception):
    """Base of every error raised by :mod:`cosim.hil`."""


class HilConfigError(HilError, ValueError):
    """A HIL setting (link, emulator, fault, key) is invalid."""


class KeyFileError(HilConfigError):
    """A key file is missing, unreadable, has open permissions or does not hold a key."""


class LinkError(HilError):
    """The adapter's session could not be opened (no answer, unresolvable host, socket failure)."""


class PlantError(HilError):
    """The emulated plant could not be (re)started with a HELLO's parameters, or a step failed."""
