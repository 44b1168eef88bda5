"""A HIL link's counters in the run's record: run.json "link" (also when the run fails) and the summary line."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent / "fixtures"))

from cosim_fixture_build import build_fixture_fmus, build_link_fmu, system_toml  # noqa: E402

from cosim.core import link_report  # noqa: E402
from cosim.core.errors import FmiCallError, RunFailed  # noqa: E402
from cosim.core.master import run_system  # noqa: E402
from cosim.core.records import Column  # noqa: E402
from cosim.core.system import load_system  # noqa: E402


@pytest.fixture(scope="module")
def fmus(tmp_path_factory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("link_fmus")
    return {**build_fixture_fmus(out), "CosimFixtureLink": build_link_fmu(out)}


def _system(tmp_path: Path, fmus, *, stop=0.1, fail_at=-1, mode=0) -> Path:
    path = tmp_path / "link.toml"
    path.write_text(system_toml(stop=stop, integ=fmus["CosimFixtureIntegrator"], last="plant",
                                last_fmu=fmus["CosimFixtureLink"],
                                last_parameters=f"fail_at_step = {fail_at}, mode = {mode}", integ_parameters=""))
    return path


def _counters(n: int) -> dict:
    return {"protocol": 3, "tick_ms": 4.0, "auth_dropped": n // 2, "dropped": {"bad_tag": n // 2, "late": 0},
            "stale_samples": n, "restarts": 0}


def test_the_final_counters_go_into_run_json_and_the_result(fmus, tmp_path):
    result = run_system(load_system(_system(tmp_path, fmus, stop=0.1)), tmp_path / "out")
    assert result.completed and result.steps == 10
    assert result.link == {"plant": _counters(10)}  # the last step's value, not the first's
    assert json.loads(result.run_json_path.read_text())["link"] == _counters(10)


def test_a_failing_step_records_the_counters_it_published(fmus, tmp_path):
    with pytest.raises(RunFailed) as err:
        run_system(load_system(_system(tmp_path, fmus, stop=1.0, fail_at=7)), tmp_path / "out")
    cause = err.value.__cause__
    assert isinstance(cause, FmiCallError) and cause.function == "fmi2DoStep"
    assert cause.status == 3 and "fmi2DoStep at t = 0.06 s returned error" in str(cause)  # fmi2Error
    assert [m for m in cause.messages if "link tripped" in m] == ["[ERROR] do_step: link tripped at step 7"]
    result = err.value.result
    assert result.steps == 6  # steps 1..6 completed; step 7 failed after publishing its counters
    doc = json.loads(result.run_json_path.read_text())
    # read again after the failure; the step was not retried (an 8th call would publish 8)
    assert doc["status"].startswith("failed: ") and doc["link"] == _counters(7)
    assert result.link == {"plant": _counters(7)}


@pytest.mark.parametrize("mode, needle", [(1, "does not parse"), (2, "got a list")])
def test_garbage_counters_keep_run_json_valid_and_say_what_is_wrong(fmus, tmp_path, mode, needle):
    result = run_system(load_system(_system(tmp_path, fmus, stop=0.05, mode=mode)), tmp_path / "out")
    link = json.loads(result.run_json_path.read_text())["link"]
    assert set(link) == {"error", "raw"} and needle in link["error"]
    assert link["error"].startswith("plant.link_counters: expected a JSON object")
    assert link["raw"] == ("not json {5" if mode == 1 else "[5]")
    assert "unreadable" in link_report.summary_line(result.link)


def test_a_system_without_link_counters_records_no_link(fmus, tmp_path):
    path = tmp_path / "plain.toml"
    path.write_text(system_toml(stop=0.05, integ=fmus["CosimFixtureIntegrator"], last="ctl",
                                last_fmu=fmus["CosimFixtureGain"], last_parameters="k = 3.0"))
    result = run_system(load_system(path), tmp_path / "out")
    assert result.link is None and "link" not in json.loads(result.run_json_path.read_text())


def test_cli_run_names_every_nonzero_counter_on_success_and_on_failure(fmus, tmp_path, capsys):
    from cosim import cli

    assert cli.main(["run", str(_system(tmp_path, fmus, stop=0.1)), "--out", str(tmp_path / "a")]) == 0
    out = capsys.readouterr().out
    assert out.rstrip().endswith("; link: auth_dropped=5, dropped.bad_tag=5, stale_samples=10 "
                                 "(protocol 3, tick_ms 4)"), out
    assert cli.main(["run", str(_system(tmp_path, fmus, stop=1.0, fail_at=3)), "--out", str(tmp_path / "b"),
                     "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "run failed: " in err and "\n  link: auth_dropped=1, dropped.bad_tag=1, stale_samples=3 " in err


def test_summary_line_and_records():
    assert link_report.summary_line(None) is None and link_report.summary_line({}) is None
    quiet = {"protocol": 2, "tick_ms": 10.0, "auth_dropped": 0, "dropped": {}, "resumed": 0}
    assert link_report.summary_line({"plant": quiet}) == "link: every counter 0 (protocol 2, tick_ms 10)"
    two = {"a": {**quiet, "restarts": 1}, "b": {**quiet, "late_samples": 2}}
    assert link_report.summary_line(two) == ("link a: restarts=1 (protocol 2, tick_ms 10); "
                                             "link b: late_samples=2 (protocol 2, tick_ms 10)")
    assert link_report.run_json_link(two) == two and link_report.run_json_link({"a": quiet}) == quiet
    assert link_report.run_json_link({}) is None
    assert link_report.parse_counters("p", "") is None and link_report.parse_counters("p", b'{"x": 1}') == {"x": 1}
    columns = (Column(component="p", variable="link_counters", unit="1", type="String"),
               Column(component="q", variable="link_counters", unit="1", type="Integer"))
    assert link_report.link_slots(columns) == {"p": 0}  # only a String output carries counters
    assert link_report.parse_counters("p", "x" * 500)["raw"] == "x" * 200  # raw text kept short
