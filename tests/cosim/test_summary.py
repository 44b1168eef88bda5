"""summary.json through cosim.paper.summary.Summary: the written text round-trips, a wrong key is named."""

from __future__ import annotations

import json

import pytest

from cosim.paper.summary import Summary, SummaryError
from summary_factory import make_summary  # tests/: on sys.path through its conftest


def test_text_round_trips_and_keeps_the_field_order(tmp_path):
    s = make_summary(test=2, T_s=30.0, s_ref=1.0, err_max_mm=(0.1, None, 0.3), violations=dict(tau=3))
    path = s.write(tmp_path / "summary.json")
    assert Summary.read(path) == s
    doc = json.loads(path.read_text())
    assert list(doc) == list(s.to_dict()) and doc["err_max_mm"] == [0.1, None, 0.3]
    assert path.read_text() == json.dumps(doc, indent=2) + "\n"
    assert list(doc["violations"]) == ["theta", "theta_dot", "theta_ddot", "tau", "tau_excess_max_mNm"]
    assert doc["bounds"]["theta_max_rad"] == list(s.bounds.theta_max_rad) and doc["solve_ms"] is None


def test_a_missing_or_unknown_key_is_named_with_the_file(tmp_path):
    doc = make_summary().to_dict()
    del doc["s_mean"]
    doc["s_avg"] = 0.9
    doc["violations"] = {**doc["violations"], "extra": 1}
    path = tmp_path / "summary.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(SummaryError, match=r"summary.json: missing key\(s\) \['s_mean'\]; unknown key\(s\) \['s_avg'\]"):
        Summary.read(path)
    doc["s_mean"] = 0.9
    del doc["s_avg"]
    with pytest.raises(SummaryError, match=r"violations: unknown key\(s\) \['extra'\]"):
        Summary.from_dict(doc, source="x")
    with pytest.raises(SummaryError, match="not JSON"):
        Summary.from_json("{", source="x")


def test_the_line_a_person_reads():
    s = make_summary(title="test 1", T_act_s=48.61234, err_max_mm=(0.23947481291016967, 0.3124, 1.3561),
                     s_mean=0.6178)
    assert s.line() == ("tracking report (completed) of test 1: T_act = 48.61 s, largest error x/y/z = "
                        "0.24 / 0.31 / 1.36 mm, s mean = 0.62, 0 hard-bound violations")
    late = make_summary(status="incomplete", xi_end=0.8712, violations=dict(theta_dot=1, theta_ddot=3, tau=12,
                                                                            tau_excess_max_mNm=0.0523))
    line = late.line()
    assert "T_act not reached (xi = 0.87)" in line and "None" not in line and "{" not in line
    assert "hard-bound violations: theta_dot in 1 step, theta_ddot in 3 steps" in line
    assert "measured torque above 0.5 mN·m in 12 steps (at most 0.052 mN·m over)" in line
    unchecked = make_summary(violations=dict(theta=None, theta_dot=None, theta_ddot=None), err_max_mm=None)
    assert "hard bounds of theta, theta_dot, theta_ddot not checked" in unchecked.line()


def test_a_summary_written_before_title_and_xi_end_still_loads():
    doc = make_summary(test=2).to_dict()
    del doc["title"], doc["xi_end"]
    old = Summary.from_dict(doc, source="old summary.json")
    assert old.title is None and old.xi_end is None and old.s_mean == make_summary(test=2).s_mean
