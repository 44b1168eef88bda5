"""Real-time hygiene: lateness percentiles, gc frozen/disabled and restored, priority asked for and restored."""

from __future__ import annotations

import gc
import json
import os
import random
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent / "fixtures"))

from cosim_fixture_build import build_fixture_fmus, write_system  # noqa: E402
from cosim_fixture_clock import FakeClock  # noqa: E402

from cosim.core import realtime  # noqa: E402
from cosim.core.errors import RunFailed  # noqa: E402
from cosim.core.master import run_system  # noqa: E402
from cosim.core.pacing import Pacer  # noqa: E402
from cosim.core.system import load_system  # noqa: E402

DT = 0.01


def test_lateness_percentiles_are_those_of_every_step():
    clock = FakeClock()
    pacer = Pacer(DT, "warn", clock=clock, sleep=clock.sleep, capacity=10)  # grows past 10
    pacer.start()
    late_ms = list(range(-50, 50))  # 100 steps: -50 .. 49 ms
    random.Random(3).shuffle(late_ms)
    for k, late in enumerate(late_ms):
        pacer.finished(k, ended_at=100.0 + (k + 1) * DT + late * 1e-3)
    s = pacer.stats()
    assert s.steps == 100 and s.overruns == 49  # 1 .. 49 ms late
    assert s.lateness_ms_p50 == pytest.approx(-0.5, abs=1e-6)  # between -1 and 0 (linear)
    assert s.lateness_ms_p99 == pytest.approx(48.01, abs=1e-6)  # 48 + 0.01 * (49 - 48)
    assert s.lateness_ms_max == pytest.approx(49.0, abs=1e-6) == s.max_lateness_ms
    assert pacer.lateness_s() == pytest.approx([v * 1e-3 for v in late_ms], abs=1e-9)


def test_lateness_is_taken_when_the_components_have_stepped_and_slack_goes_to_the_hook():
    clock = FakeClock()
    slack: list[float] = []

    def on_slack(s: float) -> None:
        slack.append(s)
        clock.now += 0.001  # a young collection costs 1 ms of the slack

    pacer = Pacer(DT, "warn", clock=clock, sleep=clock.sleep, on_slack=on_slack)
    pacer.start()
    for k, cost in enumerate([0.004, 0.012, 0.002]):
        pacer.wait(k)
        clock.now += cost
        ended = clock.now
        clock.now += 0.003  # observers after the measurement
        pacer.finished(k, ended)
    assert slack == pytest.approx([0.003])  # only before step 1 was there slack (7 ms into a 10 ms period)
    assert clock.slept == pytest.approx([0.002])  # the rest of it, after the hook's 1 ms
    # step 0 ends at 4 ms -> -6 ms; step 1 at 22 ms -> +2 ms; step 2 starts at once (25 ms), ends at 27 -> -3 ms
    # (the 3 ms of observers after each measurement are not lateness)
    assert pacer.lateness_s() == pytest.approx([-0.006, 0.002, -0.003])
    assert Pacer(DT, "warn").stats().lateness_ms_p99 is None  # no step, no percentile


class _Os:
    """Scripted OS calls: which policies / nice are allowed; records every call."""

    def __init__(self, *, allow: set[str]) -> None:
        self.allow, self.calls, self.niceness, self.policy = allow, [], 0, 0

    def api(self) -> realtime.OsApi:
        def setsched(pid, policy, param):
            name = {os.SCHED_FIFO: "SCHED_FIFO", os.SCHED_RR: "SCHED_RR"}.get(policy, "OTHER")
            self.calls.append(("set", name, param.sched_priority))
            if name != "OTHER" and name not in self.allow:
                raise PermissionError(1, "Operation not permitted")
            self.policy = policy

        def nice(inc):
            self.calls.append(("nice", inc))
            if inc < 0 and "nice" not in self.allow:
                raise PermissionError(1, "Operation not permitted")
            self.niceness += inc
            return self.niceness

        return realtime.OsApi(sched_getscheduler=lambda pid: self.policy, sched_getparam=lambda pid: os.sched_param(0),
                              sched_setscheduler=setsched, sched_param=os.sched_param, nice=nice)


@pytest.mark.parametrize("allow, obtained, refused", [
    ({"SCHED_FIFO", "SCHED_RR", "nice"}, "SCHED_FIFO", 0),
    ({"SCHED_RR"}, "SCHED_RR", 1),
    ({"nice"}, "nice", 2),
    (set(), "none", 3),
])
def test_priority_tries_fifo_then_rr_then_nice_reports_and_restores(allow, obtained, refused):
    fake = _Os(allow=allow)
    grant = realtime.PriorityGrant(api=fake.api()).acquire()
    rep = grant.report()
    assert rep["obtained"] == obtained and len(rep["refused"]) == refused
    assert all("PermissionError" in r for r in rep["refused"])
    grant.restore()
    assert fake.policy == 0 and fake.niceness == 0  # back where it started
    if obtained == "nice":
        assert rep["nice_decrease"] == realtime.NICE_DECREASE and fake.calls[-1] == ("nice", realtime.NICE_DECREASE)
    if obtained.startswith("SCHED_"):
        assert rep["priority"] == realtime.RT_PRIORITY and fake.calls[-1] == ("set", "OTHER", 0)


def test_an_exception_while_entering_or_leaving_the_section_still_gives_the_collector_back():
    # A Ctrl-C (or any non-OSError) while asking for the priority: with-statements call __exit__ only
    # after __enter__ returned, so the section must undo itself; and a failing restore must not keep
    # the collector off.
    class Interrupting(_Os):
        def api(self):
            api = super().api()
            def setsched(pid, policy, param):
                raise KeyboardInterrupt
            return realtime.OsApi(sched_getscheduler=api.sched_getscheduler, sched_getparam=api.sched_getparam,
                                  sched_setscheduler=setsched, sched_param=api.sched_param, nice=api.nice)

    was = gc.isenabled()
    gc.enable()
    try:
        with pytest.raises(KeyboardInterrupt):
            with realtime.RealtimeSection(api=Interrupting(allow=set()).api()):
                pass
        assert gc.isenabled() and gc.get_freeze_count() == 0
        section = realtime.RealtimeSection(api=_Os(allow={"SCHED_FIFO"}).api())
        with pytest.raises(RuntimeError):
            with section:
                section._grant.restore = lambda: (_ for _ in ()).throw(RuntimeError("restore failed"))
        assert gc.isenabled() and gc.get_freeze_count() == 0
    finally:
        gc.unfreeze()
        if not was:
            gc.disable()


def test_young_collections_only_with_enough_slack_and_when_due():
    calls: list[int] = []
    section = realtime.RealtimeSection(priority=False, collect=lambda gen: calls.append(gen) or 0)
    with section:
        assert calls == [2] and not gc.isenabled()  # one full collection at entry, then off
        junk = [[] for _ in range(2 * gc.get_threshold()[0])]  # gen 0 due
        section.collect_young(realtime.GC_MIN_SLACK_S / 2)
        assert calls == [2]  # too little slack: nothing
        section.collect_young(realtime.GC_MIN_SLACK_S * 2)
        assert calls[1] in (0, 1) and section.collections == 1
        del junk
    rep = section.report()
    assert rep["gc"]["young_collections"] == 1 and rep["priority"] == {"obtained": "none", "refused": ["not asked"]}


# --- in a run -------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def fmus(tmp_path_factory) -> dict[str, Path]:
    return build_fixture_fmus(tmp_path_factory.mktemp("fmus"))


def _realtime_system(tmp_path: Path, fmus, stop: float = 0.1) -> Path:
    path = write_system(tmp_path, fmus, stop=stop)
    path.write_text(path.read_text().replace("parameters = { y0 = 0.5, gain = 2.0 }",
                                             "parameters = { y0 = 0.5, gain = 2.0 }\nrealtime = true"))
    return path


def _scheduling() -> tuple[int, int]:
    return os.sched_getscheduler(0), os.nice(0)


@pytest.mark.parametrize("gc_enabled", [True, False])
def test_a_realtime_run_reports_lateness_gc_and_priority_and_restores_them(fmus, tmp_path, gc_enabled):
    before = _scheduling()
    was = gc.isenabled()
    (gc.enable if gc_enabled else gc.disable)()
    try:
        result = run_system(load_system(_realtime_system(tmp_path, fmus)), tmp_path / "out")
        assert gc.isenabled() is gc_enabled and gc.get_freeze_count() == 0
    finally:
        (gc.enable if was else gc.disable)()
    assert _scheduling() == before
    rt = json.loads(result.run_json_path.read_text())["realtime"]
    assert rt["steps"] == 10 and {"overruns", "max_lateness_ms", "skipped_periods", "slept_s", "policy"} <= set(rt)
    assert rt["lateness_ms_p50"] <= rt["lateness_ms_p99"] <= rt["lateness_ms_max"]
    assert rt["priority"]["obtained"] in ("SCHED_FIFO", "SCHED_RR", "nice", "none")
    assert rt["priority"]["obtained"] != "none" or rt["priority"]["refused"]  # nothing obtained: says why
    assert rt["gc"]["frozen_objects"] > 0


def test_a_failed_realtime_run_restores_gc_and_priority(fmus, tmp_path):
    before = _scheduling()
    assert gc.isenabled()
    system = load_system(_realtime_system(tmp_path, fmus, stop=0.5), overrides=["integ.fail_at_step=5"])
    with pytest.raises(RunFailed) as err:
        run_system(system, tmp_path / "out")
    assert gc.isenabled() and gc.get_freeze_count() == 0 and _scheduling() == before
    doc = json.loads(err.value.result.run_json_path.read_text())
    assert doc["status"].startswith("failed: FmiCallError") and doc["realtime"]["steps"] == 5
    assert doc["realtime"]["priority"]["obtained"] in ("SCHED_FIFO", "SCHED_RR", "nice", "none")


def test_a_run_can_be_told_not_to_touch_the_priority(fmus, tmp_path):
    fake = _Os(allow=set())
    result = run_system(load_system(_realtime_system(tmp_path, fmus)), tmp_path / "a", realtime_api=fake.api())
    assert result.pacing.priority["obtained"] == "none" and len(result.pacing.priority["refused"]) == 3
    result = run_system(load_system(_realtime_system(tmp_path, fmus)), tmp_path / "b", realtime_priority=False)
    assert result.pacing.priority["refused"] == ["not asked"]


def test_cli_run_can_keep_the_normal_priority(fmus, tmp_path):
    from cosim import cli

    code = cli.main(["run", str(_realtime_system(tmp_path, fmus)), "--out", str(tmp_path / "out"), "--quiet",
                     "--no-rt-priority"])
    rt = json.loads((tmp_path / "out" / "run.json").read_text())["realtime"]
    assert code == 0 and rt["priority"] == {"obtained": "none", "refused": ["not asked"]}


def test_objects_the_host_froze_stay_frozen():
    keep = [object() for _ in range(10)]
    gc.freeze()
    try:
        before = gc.get_freeze_count()
        with realtime.RealtimeSection(priority=False):
            pass
        assert gc.get_freeze_count() >= before and gc.isenabled()
    finally:
        gc.unfreeze()
    del keep
