"""The field checks as data: their wording, what they accept, and the configurations that run them."""

from __future__ import annotations

import dataclasses
import math

import pytest

from fmu_controller.config_checks import AT_LEAST_ONE, POSITIVE, WEIGHT, Check, choice, integer, real
from fmu_controller.errors import MpcConfigError
from fmu_controller.mpc_config import MpcConfig
from fmu_controller.supervisor import SupervisorConfig


@pytest.mark.parametrize("check, text", [
    (POSITIVE, "a finite number > 0"), (WEIGHT, "a finite weight >= 0"), (AT_LEAST_ONE, "an integer >= 1"),
    (real(low=0, high=1, note="eq. 2g"), "a number in [0, 1] (eq. 2g)"),
    (real(low=0, high=1, low_open=True), "a number in (0, 1]"),
    (integer(low=1, high=1000, note="steps"), "an integer from 1 to 1000 (steps)"),
    (real(low=0, low_open=True, optional=True, note="seconds"), "None or a finite number > 0 (seconds)"),
    (choice(("rti", "nlp")), "one of ['rti', 'nlp']"), (real(), "a finite number"),
])
def test_the_wording_of_each_kind(check, text):
    assert check.expected == text
    assert check.message("f", 2) == f"f: expected {text}, got 2"


def test_what_a_check_accepts():
    assert POSITIVE.accepts(1e-300) and not POSITIVE.accepts(0.0) and not POSITIVE.accepts(math.inf)
    assert not POSITIVE.accepts(True) and not POSITIVE.accepts("1") and not POSITIVE.accepts(None)
    assert AT_LEAST_ONE.accepts(1) and not AT_LEAST_ONE.accepts(1.0) and not AT_LEAST_ONE.accepts(0)
    share = real(low=0, high=1, low_open=True)
    assert share.accepts(1) and not share.accepts(0) and not share.accepts(math.nan)
    assert real(low=0, low_open=True, optional=True).accepts(None)
    assert choice(("a",)).accepts("a") and not choice(("a",)).accepts("A")
    with pytest.raises(ValueError, match="Check.kind"):
        Check("complex")


def _checked_fields(config: type) -> list[tuple[str, Check]]:
    return [(f.name, f.metadata["check"]) for f in dataclasses.fields(config) if "check" in f.metadata]


@pytest.mark.parametrize("config", [MpcConfig, SupervisorConfig])
def test_every_refused_value_of_a_field_check_is_refused_by_its_configuration(config):
    """The configurations run their fields' checks: each value a check refuses raises, naming the field."""
    fields = _checked_fields(config)
    assert len(fields) >= 7
    for name, check in fields:
        assert check.accepts({f.name: f.default for f in dataclasses.fields(config)}[name]), name
        for bad in check.rejected_values():
            assert not check.accepts(bad)
            with pytest.raises(MpcConfigError) as info:
                config(**{name: bad})
            assert info.value.field == name and str(info.value) == check.message(name, bad)
