"""``cosim run --fmu COMP=FILE``: a component run with another FMU than its system file names."""

from __future__ import annotations

import pytest

from cosim.core.errors import ConfigError
from cosim.core.fmu_choice import parse_fmu_choices, with_fmus
from cosim.core.system import load_system
from cosim.paper.table2_compare import weights_command
from cosim.paper.table2 import missing_fmus

DOC = {"components": {"controller": {"fmu": "TendonMpc.fmu", "parameters": {"N": 10}},
                      "plant": {"fmu": "MicroIgesPlant.fmu"}, "path": {"schedule": "x.csv"}}}


def test_a_choice_replaces_only_that_component_and_keeps_the_document():
    out = with_fmus(DOC, {"controller": "TendonMpcNative.fmu"}, "s.toml")
    assert out["components"]["controller"] == {"fmu": "TendonMpcNative.fmu", "parameters": {"N": 10}}
    assert out["components"]["plant"]["fmu"] == "MicroIgesPlant.fmu"
    assert DOC["components"]["controller"]["fmu"] == "TendonMpc.fmu"
    assert with_fmus(DOC, {}, "s.toml") is DOC


@pytest.mark.parametrize("name", ["robot", "path"])
def test_a_component_without_an_fmu_is_named_with_the_ones_that_have_one(name):
    with pytest.raises(ConfigError, match=rf"--fmu {name}=X.fmu: s.toml has no FMU component '{name}' "
                                          r"\(its FMU components: controller, plant\)"):
        with_fmus(DOC, {name: "X.fmu"}, "s.toml")


@pytest.mark.parametrize("item", ["controller", "controller=", "=X.fmu", "controller=X.so"])
def test_a_malformed_choice_is_named(item):
    with pytest.raises(ConfigError, match="--fmu: expected COMPONENT=FILE.fmu"):
        parse_fmu_choices([item])


def test_the_chosen_fmu_is_the_one_looked_up(tmp_path):
    from cosim.paper.scenarios import SYSTEMS_DIR

    with pytest.raises(ConfigError, match="'Nowhere.fmu' not found"):
        load_system(SYSTEMS_DIR / "test2.toml", fmu_dir=tmp_path, fmus={"controller": "Nowhere.fmu"})


def test_table2_native_runs_each_test_with_the_native_controller(tmp_path):
    command = weights_command("paper", "native")
    argv = command(tmp_path / "test2.toml", tmp_path / "out", tmp_path)
    assert argv[-2:] == ["--fmu", "controller=TendonMpcNative.fmu"]
    assert "TendonMpcNative.fmu" in missing_fmus(tmp_path, tmp_path, "TendonMpcNative.fmu")
    assert weights_command("paper", "python")(tmp_path / "t.toml", tmp_path, tmp_path)[-1] == "--quiet"
