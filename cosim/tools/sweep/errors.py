"""The errors of the sweep package."""

from __future__ import annotations

from cosim.core.errors import ConfigError


class SweepConfigError(ConfigError):
    """A sweep file is invalid; the message names the file, the key, the value and what was expected."""
