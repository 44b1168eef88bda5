"""Tests of other platforms need their cross compiler and runner: skip without them, except in CI.

``.ci/run`` installs the tools and sets ``COSIM_REQUIRE_PLATFORMS=1``: there a missing tool is a
failure, so no platform test is silently skipped in CI. On a machine without them the test is
skipped with what to install.
"""

from __future__ import annotations

import os

import pytest

REQUIRE_ENV = "COSIM_REQUIRE_PLATFORMS"


def require_platform(name: str, *, runner: bool = True) -> None:
    """Skip (or in CI fail) unless platform ``name``'s compiler (and, with ``runner``, its runner) is here."""
    from cosim.packaging.platforms import platform

    target = platform(name)
    missing = target.missing_tools() if runner else [t for t in target.missing_tools() if t == target.compiler]
    if not missing:
        return
    packages = " ".join(p for p in (target.debian_compiler, target.debian_runner if runner else "") if p)
    message = f"{name}: {', '.join(missing)} not installed (Debian: apt-get install {packages})"
    if os.environ.get(REQUIRE_ENV) == "1":
        pytest.fail(f"{message}; {REQUIRE_ENV}=1 requires every platform")
    pytest.skip(message)
