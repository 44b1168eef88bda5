"""Fixtures of the native controller's property tests (test_core_*.py)."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def open_core(native_fmu, tmp_path_factory):
    """``open_core(**parameters)``: an initialized instance of the session's TendonMpcNative.fmu
    (through fmpy alone), at the path's start posture, with ``parameters`` set."""
    from fmpy import extract, read_model_description

    from plant_models.params import MOTOR_NAMES
    from tests.native.core_fmu import START, CoreFmu

    md = read_model_description(str(native_fmu))
    unzip = extract(str(native_fmu), str(tmp_path_factory.mktemp("core")))
    start = {f"theta_{m}": x for m, x in zip(MOTOR_NAMES, START)}
    return lambda **parameters: CoreFmu(unzip, md, parameters, start)

