"""The controller FMU's parameter table against the core: one set of defaults, errors mapped by field."""

from __future__ import annotations

import dataclasses

import pytest

from cosim.core.interface import read_interface
from fmu_controller import controller_spec as spec
from fmu_controller.errors import MpcConfigError
from fmu_controller.mpc_config import MpcConfig
from fmu_controller.supervisor import SupervisorConfig
from plant_models.variable_spec import VariableSpec


def _core_default(config: type, p: VariableSpec):
    default = {f.name: f.default for f in dataclasses.fields(config)}[p.field]
    return default if p.index is None else default[p.index]


def test_every_parameter_start_is_the_core_default():
    for config, table in ((MpcConfig, spec.MPC_PARAMETERS), (SupervisorConfig, spec.SUPERVISOR_PARAMETERS)):
        for p in table:
            default = _core_default(config, p)
            if default is None:  # the FMU writes "none" as 0
                assert p.field in spec._ZERO_IS_NONE and p.start == 0.0, p.name
            else:
                expected = int(default) if isinstance(default, bool) else default  # FMI has 1/0 here
                assert p.start == expected and type(p.start) is type(expected), p.name
    # and the FMU, its parameters untouched, builds exactly the core's default configurations
    assert spec.config_from_parameters(spec.default_parameters()) == MpcConfig()
    assert spec.supervisor_from_parameters(spec.default_parameters()) == SupervisorConfig()


def test_the_fmu_ships_the_start_values_of_the_table(project_fmus):
    variables = read_interface(project_fmus / "TendonMpc.fmu").variables
    cast = {"Real": float, "Integer": int, "String": str}
    for p in spec.PARAMETERS:
        v = variables[p.name]
        assert (v.causality, v.variability, v.type) == ("parameter", "fixed", p.type), p.name
        shipped = cast[p.type](v.start if v.start is not None else "")
        assert shipped == (pytest.approx(p.start, rel=1e-15) if p.type == "Real" else p.start), p.name


def test_every_parameter_names_a_field_of_its_core_configuration():
    mpc_fields = {f.name for f in dataclasses.fields(MpcConfig)}
    sup_fields = {f.name for f in dataclasses.fields(SupervisorConfig)}
    assert {p.field for p in spec.MPC_PARAMETERS} <= mpc_fields
    assert {p.field for p in spec.SUPERVISOR_PARAMETERS} <= sup_fields
    assert spec.MODEL_FILE_PARAMETER.field is None
    assert len({p.name for p in spec.PARAMETERS}) == len(spec.PARAMETERS)
    assert len({(p.field, p.index) for p in spec.MPC_PARAMETERS}) == len(spec.MPC_PARAMETERS)


@pytest.mark.parametrize("name, value, field, index", [
    ("theta_max_e1", -3.0, "theta_max_rad", 1),
    ("theta_max_W", float("nan"), "theta_max_rad", 3),
    ("theta_dot_max", -1.0, "theta_dot_max_rad_s", 0),
    ("theta_ddot_max", 0.0, "theta_ddot_max_rad_s2", 0),
    ("tau_max", 0.0, "tau_max_mnm", 0),
    ("w_sigma", 0.0, "w_sigma", None),
    ("w_s", -1.0, "w_s", None),
    ("velocity_anchor", "estimated", "velocity_anchor", None),
    ("measurement_delay", 6, "measurement_delay_steps", None),
    ("solve_time_budget", -0.001, "solve_time_budget_s", None),
])
def test_a_rejected_parameter_is_named_from_the_error_field(name, value, field, index):
    with pytest.raises(MpcConfigError) as info:
        spec.config_from_parameters({**spec.default_parameters(), name: value})
    assert (info.value.field, info.value.index) == (field, index)
    assert str(info.value).startswith(f"parameter {name}: ")


@pytest.mark.parametrize("name, value, field", [("sup_stale_rate", 1.5, "stale_rate"),
                                                ("sup_torque_steps", 0, "torque_steps"),
                                                ("supervisor", 2, "enabled")])
def test_a_rejected_supervisor_parameter_is_named_from_the_error_field(name, value, field):
    with pytest.raises(MpcConfigError) as info:
        spec.supervisor_from_parameters({**spec.default_parameters(), name: value})
    assert info.value.field == field and str(info.value).startswith(f"parameter {name}: ")
