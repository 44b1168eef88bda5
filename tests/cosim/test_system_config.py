"""System TOML loading: every mistake is an error naming the file, the key and what exists."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent / "fixtures"))

from cosim_fixture_build import build_fixture_fmus, write_system  # noqa: E402

from cosim.core.errors import ConfigError  # noqa: E402
from cosim.core.schedule import Schedule, ScheduleTable, read_schedule_csv  # noqa: E402
from cosim.core.system import load_system, parse_override  # noqa: E402
from cosim.core.system_records import Experiment, FmuComponent, ScheduleComponent  # noqa: E402


@pytest.fixture(scope="module")
def fmus(tmp_path_factory) -> dict[str, Path]:
    return build_fixture_fmus(tmp_path_factory.mktemp("fmus"))


def _edit(path: Path, old: str, new: str) -> Path:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new))
    return path


def test_valid_system_loads_in_order_with_wildcard_expanded(fmus, tmp_path):
    system = load_system(write_system(tmp_path, fmus))
    assert [c.name for c in system.components] == ["cmd", "integ", "ctl"]
    assert isinstance(system.components[0], ScheduleComponent)
    assert isinstance(system.components[1], FmuComponent)
    assert [(str(c.source), str(c.target)) for c in system.connections] == \
        [("cmd.u", "integ.u"), ("integ.y", "ctl.y")]
    # a schedule signal without a declared unit takes the unit of the input it drives
    assert system.components[0].table.units == {"u": "rad/s"}
    assert system.experiment.n_steps == 50


@pytest.mark.parametrize("old,new,key", [
    ("[experiment]\n", "[experiment]\nstop_tme_s = 1\n", "experiment.stop_tme_s"),
    ("connections =", "conections = []\nconnections =", "conections"),
    ('interpolation = "linear"', 'interpolation = "linear"\nunit = {}', "components.cmd.unit"),
    ("[components.ctl]\n", "[components.ctl]\nparams = {}\n", "components.ctl.params"),
])
def test_unknown_key_names_key_and_file(fmus, tmp_path, old, new, key):
    path = _edit(write_system(tmp_path, fmus), old, new)
    with pytest.raises(ConfigError) as err:
        load_system(path)
    assert f"'{key}'" in str(err.value) and str(path) in str(err.value)


def test_top_level_key_after_a_table_gets_a_hint(fmus, tmp_path):
    path = write_system(tmp_path, fmus)
    text = path.read_text().split("\n", 1)
    path.write_text(text[1] + "\n" + text[0] + "\n")  # connections now inside [components.ctl]
    with pytest.raises(ConfigError, match="must come before the first"):
        load_system(path)


def test_step_size_other_than_10_ms_is_rejected(fmus, tmp_path):
    path = _edit(write_system(tmp_path, fmus), "[experiment]\n", "[experiment]\nstep_s = 0.02\n")
    with pytest.raises(ConfigError, match=r"experiment\.step_s: expected 0\.01.*got 0\.02"):
        load_system(path)
    with pytest.raises(ConfigError, match="whole number"):
        Experiment(stop_time_s=0.015)


def test_all_bad_connection_names_in_one_error(fmus, tmp_path):
    path = _edit(write_system(tmp_path, fmus), '["integ.y", "ctl.y"]',
                 '["integ.yy", "ctl.y"], ["integ.y", "ctl.k"], ["intge.y", "ctl.y"], '
                 '["integ.steps", "ctl.yyy"], ["integ.steps", "ctl.y"]')
    with pytest.raises(ConfigError) as err:
        load_system(path)
    msg = str(err.value)
    assert "5 problems" in msg
    assert "'integ' has no output 'yy' (did you mean 'y'" in msg
    assert "'k' is a parameter, not an input" in msg
    assert "component 'intge' does not exist (did you mean 'integ'" in msg
    assert "'ctl' has no input 'yyy' (did you mean 'y'" in msg
    assert "type mismatch, Integer output to Real input" in msg


def test_input_driven_twice_and_unit_mismatch(fmus, tmp_path):
    path = _edit(write_system(tmp_path, fmus), '["integ.y", "ctl.y"]',
                 '["integ.y", "ctl.y"], ["integ.y", "integ.u"], ["integ.y", "ctl.y"]')
    with pytest.raises(ConfigError) as err:
        load_system(path)
    msg = str(err.value)
    assert "unit mismatch, 'rad' output to 'rad/s' input" in msg
    assert "input ctl.y is already driven by integ.y" in msg


def test_missing_fmu_names_both_places_looked(fmus, tmp_path):
    path = _edit(write_system(tmp_path, fmus), str(fmus["CosimFixtureGain"]), "Nope.fmu")
    with pytest.raises(ConfigError) as err:
        load_system(path, fmu_dir=tmp_path / "elsewhere")
    assert str(tmp_path / "Nope.fmu") in str(err.value)
    assert str(tmp_path / "elsewhere" / "Nope.fmu") in str(err.value)


def test_fmu_found_in_fmu_dir(fmus, tmp_path):
    path = _edit(write_system(tmp_path, fmus), str(fmus["CosimFixtureGain"]), "CosimFixtureGain.fmu")
    system = load_system(path, fmu_dir=fmus["CosimFixtureGain"].parent)
    assert system.component("ctl").fmu == fmus["CosimFixtureGain"]


def test_parameters_and_overrides_checked_together(fmus, tmp_path):
    path = _edit(write_system(tmp_path, fmus), "gain = 2.0", 'gain = "fast", gian = 1.0')
    with pytest.raises(ConfigError) as err:
        load_system(path, overrides=["ctl.k=true", "integ.fail_at_step=2.5", "ctl.u=1.0",
                                     "cmd.x=1", "plant.k=1", "ctl.k=oops"])
    msg = str(err.value)
    for part in ["components.integ.parameters.gain: expected a number (Real), got 'fast'",
                 "components.integ.parameters.gian: expected a parameter of CosimFixtureIntegrator, it has no "
                 "variable 'gian' (did you mean 'gain'",
                 "--set ctl.k: expected a number (Real), got True",
                 "--set integ.fail_at_step: expected an integer (Integer), got 2.5",
                 "--set ctl.u: expected a parameter of CosimFixtureGain, 'u' is an output, not a parameter",
                 "'cmd' is a schedule", "no component 'plant'", "expected a TOML scalar"]:
        assert part in msg, part
    # an override is blamed on the command line, never on the file's parameters table
    assert "components.ctl.parameters" not in msg and "parameters.fail_at_step" not in msg


def test_every_typo_of_a_file_is_in_one_error(fmus, tmp_path):
    # A typo in [experiment] used to end the load before the parameters were looked at, so a
    # second typo came only with the next run.
    path = _edit(write_system(tmp_path, fmus), "stop_time_s =", "stop_tme_s =")
    path = _edit(path, "gain = 2.0", "gainn = 2.0")
    with pytest.raises(ConfigError) as err:
        load_system(path, overrides=["ctl.kk=1"])
    msg = str(err.value)
    assert msg.startswith(f"{path}: ")
    assert "unknown key 'experiment.stop_tme_s' (did you mean 'stop_time_s'?)" in msg
    assert "components.integ.parameters.gainn: expected a parameter of CosimFixtureIntegrator" in msg
    assert "(did you mean 'gain'?)" in msg
    assert "--set ctl.kk: expected a parameter of CosimFixtureGain" in msg and "(did you mean 'k'?)" in msg


def test_a_missing_fmu_hides_only_the_wiring_checks(fmus, tmp_path):
    path = _edit(write_system(tmp_path, fmus), str(fmus["CosimFixtureGain"]), "Nope.fmu")
    path = _edit(path, "gain = 2.0", "gainn = 2.0")
    with pytest.raises(ConfigError) as err:
        load_system(path, overrides=["ctl.k=1"], fmu_dir=tmp_path / "elsewhere")
    msg = str(err.value)
    assert "2 problems" in msg  # the missing FMU and the other component's typo
    assert "'Nope.fmu' not found" in msg and "parameters.gainn" in msg
    assert "connections" not in msg and "--set" not in msg  # nothing blamed on the absent component


def test_override_replaces_file_value(fmus, tmp_path):
    system = load_system(write_system(tmp_path, fmus), overrides=["ctl.k=0.25", "integ.fail_at_step=7"],
                         stop_time_s=0.2)
    assert system.component("ctl").parameters == {"k": 0.25}
    assert system.component("integ").parameters["fail_at_step"] == 7
    assert system.experiment.n_steps == 20
    assert parse_override('a.b="x y"') == ("a", "b", "x y")


def test_order_must_list_every_component_once(fmus, tmp_path):
    path = _edit(write_system(tmp_path, fmus), 'order = ["cmd", "integ", "ctl"]',
                 'order = ["cmd", "integ", "integ", "ctrl"]')
    with pytest.raises(ConfigError) as err:
        load_system(path)
    msg = str(err.value)
    assert "missing ['ctl']" in msg and "repeated ['integ']" in msg and "'ctrl'" in msg


def test_default_order_is_file_order(fmus, tmp_path):
    path = _edit(write_system(tmp_path, fmus), 'order = ["cmd", "integ", "ctl"]\n', "")
    assert [c.name for c in load_system(path).components] == ["cmd", "integ", "ctl"]


def test_schedule_csv_and_interpolation(tmp_path):
    csv = tmp_path / "s.csv"
    csv.write_text("time [s],a [rad],b\n0.0,0.0,10\n1.0,2.0,20\n2.0,2.0,30\n")
    table = read_schedule_csv(csv, "linear")
    assert table.units == {"a": "rad"} and table.signals == ("a", "b")
    lin = Schedule(table)
    assert lin.at(0.5) == [1.0, 15.0]
    assert lin.at(-1.0) == [0.0, 10.0] and lin.at(5.0) == [2.0, 30.0]  # clamped at both ends
    hold = Schedule(read_schedule_csv(csv, "hold"))
    assert hold.at(0.999) == [0.0, 10.0] and hold.at(1.0) == [2.0, 20.0]
    assert hold.at(100 * 0.01) == [2.0, 20.0]  # k·dt slightly off a knot still counts as on it


@pytest.mark.parametrize("kwargs,match", [
    (dict(time_s=(0.0, 0.0), values={"a": (1.0, 2.0)}), "strictly increasing"),
    (dict(time_s=(0.0, 1.0), values={"a": (1.0,)}), "expected 2 values"),
    (dict(time_s=(0.0,), values={"a": (1.0,)}, interpolation="cubic"), "interpolation"),
])
def test_schedule_table_rejects_bad_tables(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        ScheduleTable(**{"interpolation": "hold", **kwargs})


def test_schedule_csv_errors_name_file_and_row(tmp_path):
    csv = tmp_path / "bad.csv"
    csv.write_text("time_s,a\n0.0,1\n1.0,x\n")
    with pytest.raises(ConfigError, match=r"bad\.csv: row 3"):
        read_schedule_csv(csv, "hold")


@pytest.mark.parametrize("cond,needle", [
    ("integ.z >= 1", "'integ' has no output 'z'"),
    ("integ.u >= 1", "'u' is an input, not an output"),
    ("intg.y >= 1", "no component 'intg'"),
    ("integ.y => 1", "expected 'COMPONENT.OUTPUT OP NUMBER'"),
    ("integ.y >= one", "expected a number after '>='"),
])
def test_stop_when_is_checked_like_connections(fmus, tmp_path, cond, needle):
    path = _edit(write_system(tmp_path, fmus), "[experiment]\n", f'[experiment]\nstop_when = "{cond}"\n')
    with pytest.raises(ConfigError) as err:
        load_system(path)
    assert needle in str(err.value) and str(path) in str(err.value)


def test_stop_when_and_report_are_parsed(fmus, tmp_path):
    path = _edit(write_system(tmp_path, fmus), "[experiment]\n", '[experiment]\nstop_when = "integ.steps > 3"\n')
    path.write_text(path.read_text() + '\n[report]\nkind = "tracking"\ntest = 4\n')
    system = load_system(path)
    cond = system.experiment.stop_when
    assert (cond.component, cond.variable, cond.op, cond.threshold) == ("integ", "steps", ">", 3.0)
    assert not cond.holds(3) and cond.holds(4)
    assert system.report.kind == "tracking" and system.report.test == 4


@pytest.mark.parametrize("table,needle", [
    ('kind = "plots"', "report.kind: expected one of ['tracking']"),
    ('kind = "tracking"\ntest = 0', "report.test: expected a positive integer"),
    ('kind = "tracking"\ntests = 1', "unknown key 'report.tests'"),
    ("test = 1", "report.kind: required"),
])
def test_bad_report_table_is_an_error(fmus, tmp_path, table, needle):
    path = write_system(tmp_path, fmus)
    path.write_text(path.read_text() + f"\n[report]\n{table}\n")
    with pytest.raises(ConfigError) as err:
        load_system(path)
    assert needle in str(err.value)
