"""The controller core's Python binding (fmu_controller/core_binding.py, generated from nm_core.h)
and the horizons compiled on first use (fmu_controller/core_horizons.py), on the library that
TendonMpc.fmu ships."""

from __future__ import annotations

import re

import cffi
import numpy as np
import pytest

from cosim.paper.scenarios import start_posture_rad
from fmu_controller.controller_spec import VARIABLES
from fmu_controller.core_binding import HEADER, CoreInstance, CoreLibraryError, declarations, load_library
from fmu_controller.core_horizons import HorizonUnavailable, horizon_entry
from plant_models.fixed_step import NOOP_STEP_S
from plant_models.params import MOTOR_NAMES

EXPECTED = tuple((v.name, v.type) for v in VARIABLES)


@pytest.fixture
def core(core_library):
    return core_library


def _instance(core, **parameters) -> CoreInstance:
    c = CoreInstance(core, HEADER.parents[1] / "data")
    theta = core.slots["theta_R"][1]
    c.reals[theta:theta + 5] = start_posture_rad()
    for name, value in parameters.items():
        typ, slot = core.slots[name]
        {"Real": c.reals, "Integer": c.integers}[typ][slot] = value
    return c


def test_the_declarations_are_the_header_without_its_preprocessor_lines():
    header = HEADER.read_text()
    text = declarations(header)
    functions = set(re.findall(r"\b(nm_core_\w+)\(", header))
    assert len(functions) >= 15 and functions == set(re.findall(r"\b(nm_core_\w+)\(", text))
    code = re.sub(r"/\*.*?\*/", "", text, flags=re.S)  # the comments may name it
    assert "NM_CORE_API" not in code and "#if" not in code
    assert [line for line in text.splitlines() if line.startswith("#")] == ["#define NM_CORE_MAX_MESSAGES 32"]
    cffi.FFI().cdef(text)  # cffi's parser takes it as it is


def test_the_library_has_every_function_and_constant_the_header_declares(core):
    functions = set(re.findall(r"\b(nm_core_\w+)\(", HEADER.read_text()))
    assert all(callable(getattr(core.lib, name)) for name in functions)
    assert core.lib.NM_CORE_MAX_MESSAGES == 32


def test_a_library_of_another_table_is_refused_naming_the_first_difference(core):
    renamed = EXPECTED[:3] + (("theta_X", "Real"),) + EXPECTED[4:]
    with pytest.raises(CoreLibraryError, match=rf"value reference 3 is \('{EXPECTED[3][0]}', 'Real'\), expected "
                                               r"\('theta_X', 'Real'\) \(rebuild it: python -m cosim build\)"):
        load_library(core.path, renamed)
    with pytest.raises(CoreLibraryError, match=rf"built for {len(EXPECTED)} variables, expected {len(EXPECTED) - 1}"):
        load_library(core.path, EXPECTED[:-1])


def test_a_missing_library_names_its_path_and_the_command_that_builds_it(tmp_path):
    with pytest.raises(CoreLibraryError, match=rf"expected {re.escape(str(tmp_path / 'none.so'))}, which does not "
                                               r"exist \(python -m cosim build makes it\)"):
        load_library(tmp_path / "none.so")


def test_every_slot_is_the_tables_and_the_instances_arrays_are_its_own(core):
    for typ in ("Real", "Integer", "Boolean", "String"):
        slots = sorted(slot for t, slot in core.slots.values() if t == typ)
        assert slots == list(range(len(slots))), typ
    a, b = _instance(core), _instance(core)
    slot = core.slots["tau_max"][1]
    start = next(v.start for v in VARIABLES if v.name == "tau_max")
    a.reals[slot] = start / 4
    assert b.reals[slot] == start and a.reals[slot] == start / 4


def test_a_call_queues_its_messages_once_in_order(core):
    c = _instance(core)
    status, messages = c.do_step(0.0, 0.01)
    assert status == 3 and messages == [(3, "do_step: TendonMpc is not initialized; step at t = 0.0 s refused")]
    assert c.exit_initialization() == (0, [])  # the earlier message is not repeated
    assert c.do_step(0.0, 1e-12) == (0, [(0, f"step_size 1e-12 s at t = 0.0 s is at most {NOOP_STEP_S!r} s (an "
                                             f"importer's rounding): taken as a no-op")])
    status, messages = c.do_step(0.0, 0.02)
    assert status == 3 and messages == [(3, "do_step: step_size: expected 0.01 s (the controller's fixed step), "
                                            "got 0.02 s; step at t = 0.0 s refused")]


def test_a_rejected_parameter_fails_the_initialization_naming_it(core):
    status, messages = _instance(core, tau_max=-1.0).exit_initialization()
    assert status == 3 and len(messages) == 1
    level, text = messages[0]
    assert level == 3 and text.startswith("exit_initialization_mode: TendonMpc initialization rejected: parameter "
                                          "tau_max: ") and "-1.0" in text


def test_a_horizon_the_core_was_not_built_with_is_rejected_naming_those_it_has(core):
    assert not core.lib.nm_core_has_horizon(5) and core.lib.nm_core_has_horizon(10)
    status, messages = _instance(core, N=5).exit_initialization()
    assert status == 3 and messages[0][1].endswith(
        "horizon: expected one of the horizons this FMU was built for (10, 20, 30), got 5")
    status, messages = _instance(core, N=41).exit_initialization()
    assert status == 3 and messages[0][1].endswith("horizon: expected at most 40 (the controller core's buffers), "
                                                   "got 41")


def test_without_a_compiler_a_new_horizon_is_unavailable_with_the_reason(core, monkeypatch, tmp_path):
    monkeypatch.setenv("PATH", str(tmp_path))
    monkeypatch.delenv("CC", raising=False)
    with pytest.raises(HorizonUnavailable, match="horizon N = 7 is not compiled into the controller core, and this "
                                                 r"machine has no C compiler to compile it \(cc, gcc; or set CC\)"):
        horizon_entry(core, 7, cache_dir=tmp_path / "cache")


def test_a_horizon_compiled_on_first_use_plans_as_the_python_reference_does(core, tmp_path):
    """N = 5 through the core (its maths compiled here, once) against the Python reference
    controller of the same configuration, in lock-step: the same commands to 1e-9 rad."""
    from fmu_controller.mpc import MpcController
    from fmu_controller.mpc_config import MpcConfig
    from fmu_controller.torque_model import TorqueModel

    c = _instance(core, N=5)
    c.set_horizon(horizon_entry(core, 5, cache_dir=tmp_path / "cache"))
    assert [p.name.startswith("nm_horizon_5_") for p in (tmp_path / "cache").iterdir()] == [True]
    assert c.exit_initialization() == (0, [])
    reference = MpcController(MpcConfig(horizon=5), TorqueModel.load(HEADER.parents[1] / "data" / "torque_ann.npz"))
    s = core.slots
    theta, cmd = s["theta_R"][1], s["theta_cmd_R"][1]
    measured, speed, last = start_posture_rad(), np.zeros(5), -1
    for k in range(15):
        c.reals[theta:theta + 5], c.reals[s["theta_dot_R"][1]:s["theta_dot_R"][1] + 5] = measured, speed
        c.integers[s["applied_step"][1]] = last
        assert c.do_step(k * 0.01, 0.01) == (0, [])
        r = reference.step(measured, speed, applied_step=last, applied_point=0, step_index=k)
        np.testing.assert_allclose(c.reals[cmd:cmd + 5], r.command.theta_rad, rtol=0, atol=1e-9,
                                   err_msg=f"step {k}")
        assert c.integers[s["status"][1]] == int(r.status) == 0
        measured, speed = r.command.theta_rad.copy(), r.command.theta_dot_rad_s.copy()
        last = r.cmd_step
    assert len(MOTOR_NAMES) == 5 and c.reals[s["xi"][1]] > 0.0
