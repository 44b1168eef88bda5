"""CI's strict mode: a skipped native, controller-FMU or cluster test is a failure there.

Without a C compiler the native tests skip, and so do the TendonMpcNative cases of every test
run against both controller FMUs; without user namespaces the cluster test skips. On a user's
machine that is right, and the skip says why. In CI a skip there would hide that the native
controller went untested: ``.ci/run`` sets ``TENDON_CI_STRICT=1`` and the
hooks below (imported by tests/conftest.py) turn such a skip into a failure that keeps the skip's
reason. Other skips (no git, an OpenBLAS-only check) and expected failures stay as they are.
"""

from __future__ import annotations

import os

import pytest

STRICT_ENV = "TENDON_CI_STRICT"
#: Test files (paths from the project root, prefixes) whose tests must run in strict mode.
MUST_RUN_PATHS = ("tests/native/", "tests/cosim/test_sweep_cluster.py")
#: Fixtures that put a test on the native controller FMU: a test using one must run.
MUST_RUN_FIXTURES = frozenset({"controller_fmu", "native_fmu"})
#: A skip whose reason says this is the native code missing a compiler, wherever the test is.
NO_COMPILER = "no C compiler"


def strict() -> bool:
    """Whether strict mode is on (``TENDON_CI_STRICT`` set to 1)."""
    value = os.environ.get(STRICT_ENV, "")
    if value not in ("", "0", "1"):
        raise pytest.UsageError(f"{STRICT_ENV}: expected 0 or 1 (or unset), got {value!r}")
    return value == "1"


def pytest_configure(config) -> None:
    """A value of ``TENDON_CI_STRICT`` other than 0 or 1 stops the run before any test."""
    strict()


def _reason(longrepr) -> str:
    """The reason of a skip report (pytest keeps it as (path, line, "Skipped: reason"))."""
    if isinstance(longrepr, tuple) and len(longrepr) == 3:
        return str(longrepr[2])
    return str(longrepr)


def must_run(nodeid: str, fixtures=(), reason: str = "") -> bool:
    """Whether a test (its node id, its fixtures, its skip's reason) may not skip in strict mode."""
    return (nodeid.split("::")[0].startswith(MUST_RUN_PATHS) or bool(MUST_RUN_FIXTURES.intersection(fixtures))
            or NO_COMPILER in reason)


def _fail(report, what: str) -> None:
    reason = _reason(report.longrepr)
    report.outcome = "failed"
    report.longrepr = (f"{what} skipped with {STRICT_ENV}=1, where it must run: {reason}\n"
                       f"(install what it names; .ci/run installs a C compiler and the dev extra)")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """A must-run test's skip (in set-up or in its body) becomes a failure in strict mode."""
    outcome = yield
    report = outcome.get_result()
    if not report.skipped or hasattr(report, "wasxfail") or not strict():
        return
    if must_run(item.nodeid, getattr(item, "fixturenames", ()), _reason(report.longrepr)):
        _fail(report, f"test {item.nodeid}")


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    """A must-run module skipped as a whole (a module-level skip) is a collection error in strict mode."""
    outcome = yield
    report = outcome.get_result()
    if report.skipped and strict() and must_run(report.nodeid, (), _reason(report.longrepr)):
        _fail(report, f"module {report.nodeid}")
