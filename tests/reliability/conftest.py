"""Shared pieces of the reliability suite: FMU instances through fmpy's low-level API.

Instances are terminated, never freed: pythonfmu 0.7.0's fmi2FreeInstance corrupts the shared
interpreter (see cosim.core.master), and the session ends with os._exit (tests/conftest.py).
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any, Callable, Iterator

import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave


@pytest.fixture(scope="session")
def open_fmu(project_fmus, tmp_path_factory) -> Callable[..., Any]:
    """``open_fmu(name, **parameters)``: a context manager yielding ``(slave, vr)`` for an initialized
    instance of ``name`` (e.g. "TendonMpc") from the session's freshly built FMUs, with the
    parameters set before initialization (str -> setString, int -> setInteger, else setReal)."""
    unpacked: dict[str, tuple[Any, str]] = {}

    @contextlib.contextmanager
    def _open(name: str, *, inputs: dict[str, float] | None = None,
              **parameters: Any) -> Iterator[tuple[FMU2Slave, dict[str, int]]]:
        if name not in unpacked:
            path = str(Path(project_fmus) / f"{name}.fmu")
            unpacked[name] = (read_model_description(path), extract(path, str(tmp_path_factory.mktemp(name))))
        md, unzip = unpacked[name]
        vr = {v.name: v.valueReference for v in md.modelVariables}
        slave = FMU2Slave(guid=md.guid, unzipDirectory=unzip, modelIdentifier=md.coSimulation.modelIdentifier,
                          instanceName=name.lower())
        slave.instantiate(loggingOn=False)
        slave.setupExperiment(startTime=0.0)
        slave.enterInitializationMode()
        for key, value in parameters.items():
            if isinstance(value, str):
                slave.setString([vr[key]], [value])
            elif isinstance(value, int) and not isinstance(value, bool):
                slave.setInteger([vr[key]], [value])
            else:
                slave.setReal([vr[key]], [float(value)])
        for key, value in (inputs or {}).items():
            slave.setReal([vr[key]], [float(value)])
        slave.exitInitializationMode()
        try:
            yield slave, vr
        finally:
            slave.terminate()  # never freeInstance: see the module docstring

    return _open

