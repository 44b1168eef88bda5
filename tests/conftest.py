"""Session-wide test set-up.

pythonfmu's native wrapper can abort a process at exit ("corrupted double-linked list", exit 134)
after several pythonfmu FMUs were loaded into it: a use-after-free in its unload handlers, not in
our code. A test session that loaded FMUs must not be at its mercy, so once pytest has printed its
summary we flush and leave with os._exit(exit status), skipping the library's unload handlers.
tests/cosim/test_exit_isolation.py checks that CLI runs, which do the same, exit cleanly.
"""

from __future__ import annotations

import os
import sys

# CI's strict mode (TENDON_CI_STRICT=1): a skipped native, controller-FMU or cluster test fails.
from strict_skips import pytest_configure, pytest_make_collect_report, pytest_runtest_makereport  # noqa: F401


def pytest_unconfigure(config) -> None:  # runs after the terminal summary is written
    status = getattr(config, "_tendon_exitstatus", None)
    if status is None:
        return
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(int(status))


def pytest_sessionfinish(session, exitstatus) -> None:
    session.config._tendon_exitstatus = exitstatus


from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def project_fmus(tmp_path_factory):
    """Every registered FMU of the project, built once per test session into a temp dir.

    Tests never depend on a ``build/fmus`` left over from an earlier ``python -m cosim build``:
    CI starts from a clean clone.
    """
    from cosim.core.errors import BuildError
    from cosim.packaging.fmu_build import REGISTRY, build_all
    from cosim.packaging.native_fmu import NoCompilerError, build_native_fmu

    out = tmp_path_factory.mktemp("fmus")
    try:
        outcomes = build_all(out, REGISTRY)
    except BuildError as exc:  # TendonMpc.fmu carries the C core: without a compiler there is none
        if isinstance(exc.__cause__, NoCompilerError):
            pytest.skip(f"no C compiler: the controller FMUs cannot be built here ({exc})")
        raise
    try:  # TendonMpcNative.fmu beside them, as `cosim build` does (tests of it skip without a compiler)
        outcomes.append(build_native_fmu(out))
        # TendonMpcNative3.fmu (FMI 3.0), for this host only: its other platforms' binaries are
        # built and checked by `cosim build` (the same C as TendonMpcNative.fmu's, which the session
        # builds for every platform whose compiler is here); here they would cost two more full builds
        outcomes.append(build_native_fmu(out, fmi_version=3, platforms=("linux64",)))
    except NoCompilerError:
        pass
    failed = [o for o in outcomes if o.path is None or o.problems]
    if failed:
        raise RuntimeError(f"building the project's FMUs failed: {failed}")
    return out


def _native(project_fmus, name: str):
    path = project_fmus / f"{name}.fmu"
    if not path.is_file():
        pytest.skip(f"no C compiler: {name}.fmu is not built here")
    return path


@pytest.fixture(scope="session")
def native_fmu(project_fmus):
    """TendonMpcNative.fmu of the session's FMUs (skip without a C compiler: it is not built then)."""
    return _native(project_fmus, "TendonMpcNative")


@pytest.fixture(scope="session")
def native3_fmu(project_fmus):
    """TendonMpcNative3.fmu (FMI 3.0) of the session's FMUs (skip without a C compiler)."""
    return _native(project_fmus, "TendonMpcNative3")


@pytest.fixture(scope="session")
def core_library(project_fmus, tmp_path_factory):
    """The controller core library inside the session's TendonMpc.fmu, extracted and loaded
    (fmu_controller.core_binding)."""
    from cosim.packaging.core_library import library_of_fmu

    return library_of_fmu(project_fmus / "TendonMpc.fmu", tmp_path_factory.mktemp("core"))


#: The controller FMUs a test can run against (the ``controller_fmu`` fixture): the Python one and the
#: native one (same variables, same answers; the native one is skipped where no C compiler built it).
CONTROLLER_FMU_NAMES = ("TendonMpc", "TendonMpcNative")


@pytest.fixture(params=CONTROLLER_FMU_NAMES)
def controller_fmu(request, project_fmus) -> str:
    """The model name of one controller FMU (the test runs once per controller FMU)."""
    if not (Path(project_fmus) / f"{request.param}.fmu").is_file():
        pytest.skip(f"{request.param}.fmu is not built here (no C compiler)")
    return request.param


@pytest.fixture
def saved_figures(monkeypatch):
    """Every figure the test saves, for :meth:`plot_check.SavedFigures.check` (content of a PNG)."""
    from matplotlib.figure import Figure

    from plot_check import SavedFigures

    saved = SavedFigures()
    monkeypatch.setattr(Figure, "savefig", saved.wrap(Figure.savefig))
    return saved
