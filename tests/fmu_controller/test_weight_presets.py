"""Weight presets: "paper" is the defaults, a preset sets the weights left at their defaults, an
unknown name is an error naming the parameter, the value and the choices."""

from __future__ import annotations

import pytest

from fmu_controller import controller_spec, weight_presets
from fmu_controller.errors import MpcConfigError
from fmu_controller.mpc_config import MpcConfig


@pytest.fixture
def presets_file(tmp_path, monkeypatch):
    path = tmp_path / "weight_presets.toml"
    path.write_text('[fast]\nobtained = "a test preset"\nw_p = 2e8\nw_t = 4.0\n')
    monkeypatch.setattr(weight_presets, "PRESETS_FILE", path)
    return path


def test_the_paper_preset_is_the_defaults_and_ships_by_default():
    assert MpcConfig() == MpcConfig(weights="paper")
    assert controller_spec.default_parameters()["weights"] == "paper"
    assert weight_presets.preset_names()[0] == "paper"


def test_a_preset_sets_the_weights_left_at_their_defaults(presets_file):
    cfg = MpcConfig(weights="fast")
    assert cfg.w_p == (2e8,) * 3 and cfg.w_t == (4.0,) * 6
    assert cfg.w_s == MpcConfig().w_s and cfg.w_a == MpcConfig().w_a  # not in the preset
    assert MpcConfig(weights="fast", w_t=7.0).w_t == (7.0,) * 6  # a weight set by hand wins


def test_an_unknown_preset_names_the_parameter_the_value_and_the_choices(presets_file):
    with pytest.raises(MpcConfigError, match=r"weights: expected one of \['paper', 'fast'\], got 'nope'") as err:
        MpcConfig(weights="nope")
    assert err.value.field == "weights"
    values = {**controller_spec.default_parameters(), "weights": "nope"}
    with pytest.raises(MpcConfigError, match=r"parameter weights: weights: expected one of"):
        controller_spec.config_from_parameters(values)


def test_a_bad_presets_file_is_reported_with_its_key(tmp_path, monkeypatch):
    path = tmp_path / "bad.toml"
    path.write_text('[fast]\nobtained = "x"\nw_q = 1.0\n')
    monkeypatch.setattr(weight_presets, "PRESETS_FILE", path)
    with pytest.raises(MpcConfigError, match=r"\[fast\]: expected the keys"):
        MpcConfig(weights="fast")


def test_every_shipped_preset_loads_and_configures_a_controller():
    names = weight_presets.preset_names()
    assert names[0] == "paper" and len(names) == len(set(names))
    for name in names[1:]:
        weights = weight_presets.preset(name)
        assert weights and set(weights) <= set(weight_presets.PRESET_FIELDS)
        cfg = MpcConfig(weights=name)
        for field, value in weights.items():  # each weight the preset names is the one configured
            configured = getattr(cfg, field)
            assert (configured == value) if not isinstance(configured, tuple) else set(configured) == {value}
