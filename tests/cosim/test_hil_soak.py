"""hil-soak: rows and verdicts from synthetic files, scenario/CLI parsing, the orchestration with fakes."""

from __future__ import annotations

import json
import os
import socket
import sys
import time
from pathlib import Path

import pytest

from cosim import cli

from cosim.tools import hil_soak, soak_report
from cosim.core.errors import ConfigError
from cosim.tools.soak_forgery import Attacker, variants
from cosim.tools.soak_report import ROW_KEYS, build_row, checks_for, verdict

FAKES = Path(__file__).parent / "fixtures" / "soak_fakes"
HEADER = ("time [s],controller.xi [1],controller.fault [1],controller.fault_reason [1],plant.stale_samples [1],"
          "plant.auth_dropped [1]")
BOUNDS = {"tau_max_mnm": 1.0, "theta_dot_max_rad_s": 100.0, "theta_ddot_max_rad_s2": 100.0,
          "theta_max_rad": [280.0, 55.0, 47.0, 74.0, 74.0]}
PLANT = {"err_max_mm": [0.5, 0.4, 0.3], "s_mean": 0.6, "tau_abs_max_mNm": 1.25, "bounds": BOUNDS,
         "violations_measured": {"theta": 0, "theta_dot": 0, "theta_ddot": 2}}
LINK = {"protocol": 3, "tick_ms": 4.0, "auth_dropped": 0, "dropped": {}, "stale_samples": 10, "late_samples": 1,
        "missed_commands": 12, "interp_clamps": 6, "missed_ticks": 0, "restarts": 1, "resumed": 2,
        "reconnecting_steps": 8}
TRACKING_CHECKS = ["completed", "0 commanded violations", "0 measured violations", "s_mean >= 0.9·plant",
                   "err_max <= plant + 0.1 mm", "tau excess <= plant + 0.05 mN·m"]


def _run_dir(tmp: Path, *, status="completed", fault_from: int | None = None, n=11, extra: dict | None = None,
             summary: dict | None = None, link: dict | str | None = LINK) -> Path:
    d = tmp / "run"
    d.mkdir(parents=True)
    rows = [HEADER]
    for k in range(n):
        fault = int(fault_from is not None and k >= fault_from)
        reason = '"why, exactly"' if fault else ""  # a quoted text cell, as CsvLog writes one
        rows.append(f"{k * 0.01!r},0.0,{fault},{reason},{k},{3 if k == n - 1 else 0}")
    (d / "trajectory.csv").write_text("\n".join(rows) + "\n")
    run = {"status": status, "stop_reason": "stop time reached" if status == "completed" else None,
           "realtime": {"lateness_ms_p99": -7.25}, **({"link": link} if link is not None else {}), **(extra or {})}
    (d / "run.json").write_text(json.dumps(run))
    (d / "summary.json").write_text(json.dumps(summary if summary is not None else {
        "err_max_mm": [0.52, 0.41, 0.39], "s_mean": 0.57, "tau_abs_max_mNm": 1.28, "bounds": BOUNDS,
        "violations": {"theta": 0, "theta_dot": 0, "theta_ddot": 0, "tau": 4, "tau_excess_max_mNm": 0.28},
        "violations_measured": {"theta": 0, "theta_dot": 0, "theta_ddot": 0}}))
    return d


def _emu(tmp: Path, **counts) -> Path:
    doc = {"ticks": 100, "missed_commands": 12, "auth_dropped": 40, "foreign_applied": 0,
           "stall_injected_applied_step": None, "tick_ms": 10.0, "interp_clamps": 3, **counts}
    path = tmp / "emulator.json"
    path.write_text(json.dumps(doc))
    return path


def test_a_completed_row_takes_every_key_from_its_source(tmp_path):
    row = build_row("loss10", run_dir=_run_dir(tmp_path), emulator_json=_emu(tmp_path), plant_summary=PLANT)
    assert tuple(row) == ROW_KEYS
    assert row == {
        "scenario": "loss10", "outcome": "completed", "stop_reason": "stop time reached",
        "err_max_mm": [0.52, 0.41, 0.39], "err_plant_max_mm": [0.5, 0.4, 0.3], "s_mean": 0.57, "s_plant_mean": 0.6,
        "violations": {"theta": 0, "theta_dot": 0, "theta_ddot": 0},
        "meas_violations": {"theta": 0, "theta_dot": 0, "theta_ddot": 0},
        "meas_violations_plant": {"theta": 0, "theta_dot": 0, "theta_ddot": 2},
        "tau_excess_max_mNm": 0.28,
        "tau_meas_excess_max_mNm": pytest.approx(0.28), "tau_meas_excess_plant_mNm": pytest.approx(0.25),
        "missed_commands": 12, "stale_samples": 10, "lateness_ms_p99": -7.25,
        "auth_dropped": 43,  # emulator 40 + the adapter's last plant.auth_dropped 3
        "other_version_dropped": 0, "forged_applied": 0, "fault_to_stop_s": None,
        "tick_ms": 4.0, "tick_ms_source": "link",
        "interpolation_clamps": 6,  # the adapter's view first (the emulator says 10 ms, 3)
        "restarts": 1, "resumed": 2}
    checks = checks_for(row)
    assert verdict(checks) == "pass" and [c.name for c in checks] == TRACKING_CHECKS


def test_a_supervised_stop_row_measures_fault_to_stop_from_the_injection(tmp_path):
    extra = {"supervised_stop": {"component": "controller", "code": 2, "reason": "motor gap 0.4 rad > 0.3 rad",
                                 "t_fault_s": 0.07, "t_halted_s": 0.09}}
    run_dir = _run_dir(tmp_path, status="failed: supervised stop: motor gap 0.4 rad > 0.3 rad", fault_from=7,
                       extra=extra)
    row = build_row("severe", run_dir=run_dir, emulator_json=_emu(tmp_path, stall_injected_applied_step=2),
                    plant_summary=PLANT)
    assert row["outcome"] == "supervised_stop" and row["stop_reason"] == "motor gap 0.4 rad > 0.3 rad"
    assert row["fault_to_stop_s"] == pytest.approx(0.07 - 0.02)  # first fault row at 0.07 s, injected at step 2
    assert verdict(checks_for(row)) == "pass"
    late = dict(row, fault_to_stop_s=0.26)
    assert [c.passed for c in checks_for(late)] == [True, False, True]
    assert verdict(checks_for(dict(row, fault_to_stop_s=None))) == "FAIL"  # no evidence is no pass


@pytest.mark.parametrize("status, error, outcome, reason", [
    ("failed: FmiCallError: watchdog", None, "failed", "boom"),
    ("running", None, "failed", "run.json still says running: the master was killed"),
    ("completed", "the run was killed after the 5 s timeout", "failed", "the run was killed after the 5 s timeout"),
])
def test_failed_runs_are_rows_with_their_error(tmp_path, status, error, outcome, reason):
    run_dir = _run_dir(tmp_path, status=status, extra={"error": "boom"})
    row = build_row("clean", run_dir=run_dir, emulator_json=_emu(tmp_path), plant_summary=PLANT, error=error)
    assert row["outcome"] == outcome and row["stop_reason"] == reason
    assert verdict(checks_for(row)) == "FAIL"


def test_missing_files_give_none_and_failed_verdicts(tmp_path):
    row = build_row("forgery", run_dir=tmp_path / "nothing", emulator_json=tmp_path / "none.json", plant_summary=None)
    assert row["outcome"] == "failed" and row["stop_reason"] == "no run.json: the run did not start"
    assert all(row[k] is None for k in ("err_max_mm", "s_mean", "auth_dropped", "forged_applied", "stale_samples"))
    assert verdict(checks_for(row, forged_sent=10)) == "FAIL"


@pytest.mark.parametrize("change, failed", [
    ({"violations": {"theta": 0, "theta_dot": 1, "theta_ddot": 0}}, "0 commanded violations"),
    ({"meas_violations": {"theta": 0, "theta_dot": 0, "theta_ddot": 1}}, "0 measured violations"),
    ({"meas_violations": {"theta": 3, "theta_dot": 0, "theta_ddot": 0}}, "0 measured violations"),
    ({"tau_meas_excess_max_mNm": 0.31}, "tau excess <= plant + 0.05 mN·m"),  # 0.31 > 0.25 + 0.05
    ({"s_mean": 0.53}, "s_mean >= 0.9·plant"),  # 0.53 < 0.54
    ({"err_max_mm": [0.52, 0.51, 0.39]}, "err_max <= plant + 0.1 mm"),  # y: 0.51 > 0.4 + 0.1
    ({"outcome": "supervised_stop"}, "completed"),
])
def test_each_tracking_target_can_fail(tmp_path, change, failed):
    row = build_row("burst", run_dir=_run_dir(tmp_path), emulator_json=_emu(tmp_path), plant_summary=PLANT)
    row.update(change)
    assert [c.name for c in checks_for(row) if not c.passed] == [failed]


def test_forgery_verdict_needs_no_applied_forgery_and_every_forgery_dropped(tmp_path):
    row = build_row("forgery", run_dir=_run_dir(tmp_path), emulator_json=_emu(tmp_path), plant_summary=PLANT)
    assert verdict(checks_for(row, forged_sent=43)) == "pass"
    assert verdict(checks_for(row, forged_sent=44)) == "FAIL"
    assert verdict(checks_for(row)) == "FAIL"  # the attacker's count is missing
    assert verdict(checks_for(dict(row, forged_applied=1), forged_sent=1)) == "FAIL"
    # v1 datagrams (no tag) are unauthenticated: in auth_dropped too, and counted apart (v1_datagrams)
    assert verdict(checks_for(row, forged_sent=38, v1_sent=5, v1_counted=5)) == "pass"
    assert [c.name for c in checks_for(row, forged_sent=43, v1_sent=5, v1_counted=5) if not c.passed] == [
        "auth_dropped (+ bad_version) >= forged sent"]
    assert [c.name for c in checks_for(row, forged_sent=38, v1_sent=5, v1_counted=4) if not c.passed] == [
        "v1 datagrams all dropped"]
    assert verdict(checks_for(row, forged_sent=38, v1_sent=5)) == "FAIL"
    # copies of the adapter's HELLO of the other version are dropped as bad_version, not authentication
    assert verdict(checks_for(dict(row, other_version_dropped=4), forged_sent=47)) == "pass"
    assert verdict(checks_for(dict(row, other_version_dropped=4), forged_sent=48)) == "FAIL"


def test_outputs_table_verdicts_and_plot(tmp_path, saved_figures):
    rows = [build_row("clean", run_dir=_run_dir(tmp_path / "a"), emulator_json=_emu(tmp_path), plant_summary=PLANT),
            soak_report.failed_row("delay", "the master exited with code 2: bad | option")]
    checks = {r["scenario"]: checks_for(r) for r in rows}
    soak_report.write_json(rows, tmp_path)
    assert json.loads((tmp_path / "soak.json").read_text()) == rows
    md = soak_report.markdown(rows, checks)
    assert "| clean | completed | 0.52 / 0.41 / 0.39 | 0.5 / 0.4 / 0.3 |" in md
    assert "bad \\| option" in md and "| delay | FAIL | completed | FAIL | failed |" in md
    table = soak_report.verdict_table(rows, checks)
    assert "clean     pass" in table and "delay     FAIL" in table
    saved_figures.check(soak_report.plot(rows, tmp_path / "soak.png"), axes=4)  # errors; s; torque; violations


def test_scenario_parsing_and_cli_errors(capsys):
    assert hil_soak.parse_scenarios(None) == (
        "clean", "loss10", "burst", "delay", "stall", "cpu", "severe", "forgery", "delay_stall", "loss_delay_stall",
        "jitter_stall", "reorder_dup", "restart", "tick_1ms", "tick_2ms", "tick_4ms", "tick_8ms")
    assert hil_soak.parse_scenarios("severe, clean") == ("severe", "clean")
    with pytest.raises(ConfigError, match=r"expected comma-separated names from clean, .*got 'clean,nope' \(unknown: nope\)"):
        hil_soak.parse_scenarios("clean,nope")
    with pytest.raises(ConfigError, match=r"expected every scenario once, got clean repeated"):
        hil_soak.parse_scenarios("clean,clean")
    assert cli.main(["hil-soak", "--scenarios", "clean,nope"]) == 2
    assert "unknown: nope" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["hil-soak", "--timeout", "soon"])
    with pytest.raises(ConfigError, match=r"run_timeout_s: expected a positive number of seconds, got -1"):
        hil_soak.SoakConfig(out_dir=Path("x"), run_timeout_s=-1)


def test_forgery_variants_change_what_they_say():
    d = b"MIHL\x02\x02\x00\x00" + (7).to_bytes(4, "little") + (41).to_bytes(4, "little") + bytes(8) + b"P" * 10 + b"T" * 16
    got = dict(variants(d))
    assert got["replay"] == d
    assert sum(a != b for a, b in zip(got["flipped_byte"], d)) == 1 and got["flipped_byte"][-16:] == d[-16:]
    assert int.from_bytes(got["bumped_seq"][12:16], "little") == 1041 and got["bumped_seq"][-16:] == d[-16:]
    assert got["v1"][4] == 1 and got["v1"][5:] == d[5:]


def test_attacker_replays_and_forges_each_captured_datagram_once():
    now = [0.0]
    target = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    target.bind(("127.0.0.1", 0))
    target.settimeout(2)
    attacker = Attacker(clock=lambda: now[0])
    tap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        attacker._target = target.getsockname()
        d = b"MIHL\x02\x02\x00\x00" + bytes(16) + b"P" * 8 + b"T" * 16
        tap.sendto(d, ("127.0.0.1", attacker.tap_port))
        for _ in range(200):  # until the capture arrives (loopback: at once)
            attacker.poll()
            if attacker.captured:
                break
        assert attacker.captured == 1 and not attacker.sent  # not before ~50 ms
        now[0] = 0.06
        attacker.poll()
        received = {target.recvfrom(4096)[0] for _ in range(4)}
        assert received == {v for _, v in variants(d)}
        tap.sendto(d, ("127.0.0.1", attacker.tap_port))  # the tap copies our replay back: ignored
        for _ in range(20):
            attacker.poll()
        assert attacker.report() == {"captured": 1, "sent": {"replay": 1, "flipped_byte": 1, "bumped_seq": 1, "v1": 1},
                                     "forged_sent": 3, "v1_sent": 1, "send_errors": 0}
    finally:
        attacker.stop()
        tap.close()
        target.close()


def test_the_soak_orchestrates_children_and_keeps_every_row(tmp_path):
    """Fake emulator and master (no FMUs): ports, key, attacker, busy load, rows, partial results."""
    out = tmp_path / "soak"
    lines: list[str] = []
    config = hil_soak.SoakConfig(
        out_dir=out, quick=True, scenarios=("clean", "stall", "delay", "severe", "forgery", "cpu", "delay_stall",
                                            "restart", "tick_4ms"),
        emulator_cmd=(sys.executable, str(FAKES / "soak_fake_emulator.py")),
        master_cmd=(sys.executable, str(FAKES / "soak_fake_master.py")),
        key_cmd=(sys.executable, "-c", "raise SystemExit(2)"),  # no hil-key: the soak writes the key itself
        run_timeout_s=60, overrides=("controller.sup_tracking_error=0.003",))
    result = hil_soak.run_soak(config, say=lines.append)
    key = out / "hil.key"
    assert key.stat().st_mode & 0o777 == 0o600 and len(key.read_text().strip()) == 64
    rows = {r["scenario"]: r for r in result.rows}
    assert list(rows) == ["clean", "stall", "delay", "severe", "forgery", "cpu", "delay_stall", "restart", "tick_4ms"]
    assert json.loads(result.json_path.read_text()) == list(result.rows)
    assert rows["clean"]["outcome"] == "completed" and rows["clean"]["err_plant_max_mm"] == [0.5, 0.4, 0.3]
    assert rows["clean"]["missed_commands"] == 7 and rows["clean"]["lateness_ms_p99"] == -6.5
    assert rows["clean"]["auth_dropped"] == 2  # emulator 0 + adapter column 2
    assert rows["delay"]["outcome"] == "failed"
    assert "exited with code 2" in rows["delay"]["stop_reason"] and "key_file" in rows["delay"]["stop_reason"]
    assert rows["severe"]["outcome"] == "supervised_stop"
    assert rows["severe"]["fault_to_stop_s"] == pytest.approx(0.2)  # 5.2 s - step 500 * 0.01 s
    argv = {name: json.loads((out / name / "emulator.json").read_text())["argv"] for name in ("clean", "severe")}
    assert "--stall-motor" not in argv["clean"] and argv["severe"][-4:] == ["--stall-motor", "R", "--stall-at", "5"]
    assert argv["clean"][argv["clean"].index("--key-file") + 1] == str(out / "hil.key")
    attack = json.loads((out / "forgery" / "attacker.json").read_text())
    assert attack["captured"] == 20 and attack["forged_sent"] == 60 and attack["v1_sent"] == 20  # 4 per capture
    # the fake robot drops 60 forged + 20 untagged v1 datagrams, the fake adapter column adds 2
    assert rows["forgery"]["auth_dropped"] == 60 + 20 + 2 and rows["forgery"]["forged_applied"] == 0
    assert [c.name for c in result.checks["forgery"]] == ["forged_applied = 0", "auth_dropped (+ bad_version) >= forged sent",
                                                          "v1 datagrams all dropped"]
    verdicts = {name: verdict(cs) for name, cs in result.checks.items()}
    assert verdicts == {"clean": "pass", "stall": "pass", "delay": "FAIL", "severe": "pass", "forgery": "pass",
                        "cpu": "pass", "delay_stall": "pass", "restart": "pass", "tick_4ms": "pass"}
    # the new scenarios' options reached the children (the fake master asserts delay_stall's --inject-stall 0.05,5)
    argv = {name: json.loads((out / name / "emulator.json").read_text())["argv"]
            for name in ("delay_stall", "restart", "tick_4ms")}
    assert argv["delay_stall"][-2:] == ["--delay-ms", "15"]
    assert argv["restart"][-4:] == ["--restart-at", "5", "--restart-gap-ms", "150"]  # quick: inside the 10 s
    assert argv["tick_4ms"][-2:] == ["--tick-ms", "4"]
    assert rows["tick_4ms"]["tick_ms"] == 4.0 and rows["tick_4ms"]["interpolation_clamps"] == 0  # link's, not emu's 5
    assert "driver tick = 4 ms" in [c.name for c in result.checks["tick_4ms"]]
    assert (rows["restart"]["restarts"], rows["restart"]["resumed"]) == (1, 1)
    assert [c.name for c in result.checks["restart"]][-2:] == ["restarts >= 1", "resumed >= 1"]
    assert (rows["clean"]["restarts"], rows["clean"]["tau_meas_excess_max_mNm"]) == (0, pytest.approx(0.23))
    assert rows["clean"]["tau_meas_excess_plant_mNm"] == pytest.approx(0.2)
    # cpu's master wrote no link object: n/a, clamps from the emulator, and nothing judged needs them
    assert (rows["cpu"]["restarts"], rows["cpu"]["resumed"], rows["cpu"]["interpolation_clamps"]) == (None, None, 0)
    md = (out / "soak.md").read_text()
    assert "\n| cpu | 10 | 7 | 10 | 0 | n/a | n/a |" in md
    assert not result.all_passed and result.png_path is not None and result.png_path.is_file()
    assert md.count("\n| delay | failed |") == 2  # in the motion table and in how each run ended
    assert md.count("\n| delay | FAIL |") == 6  # its verdict lines
    assert lines[0] == "plant reference: started" and lines[1].startswith("plant reference: completed")
    assert lines[2] == "[1/9] clean: started (no faults)" and lines[3].startswith("[1/9] clean: completed in ")
    assert any(line.startswith("[3/9] delay: failed in ") for line in lines)
    for run_json in (out / "plant" / "run.json", out / "clean" / "run" / "run.json"):  # --set reaches every run
        assert json.loads(run_json.read_text())["sets"]["controller.sup_tracking_error"] == "0.003"
    # the plant reference of the same window and overrides is reused by the next soak, not with other overrides
    again = hil_soak.run_soak(hil_soak.SoakConfig(**{**config.__dict__, "scenarios": ("clean",)}), say=lines.append)
    assert f"plant reference: reusing {out / 'plant'}" in lines and again.all_passed
    lines.clear()
    hil_soak.run_soak(hil_soak.SoakConfig(**{**config.__dict__, "scenarios": ("clean",), "overrides": ()}),
                      say=lines.append)
    assert lines[0] == "plant reference: started"


def test_the_soaks_key_command_writes_its_key_inside_a_git_work_tree(tmp_path):
    """The soak's --out (by default results/hil_soak) lies in the project's work tree, where
    hil-key refuses a key without --force: the soak's own command must still write it."""
    import shutil
    import subprocess

    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    repo = tmp_path / "repo"
    subprocess.run(["git", "init", "-q", str(repo)], check=True, capture_output=True, timeout=60)
    key = repo / "results" / "hil_soak" / "hil.key"
    key.parent.mkdir(parents=True)
    config = hil_soak.SoakConfig(out_dir=key.parent)
    done = subprocess.run([*config.key_cmd, str(key)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr  # written by hil-key itself, not by make_key's fallback
    assert key.stat().st_mode & 0o777 == 0o600 and len(key.read_text().strip()) == 64
    assert hil_soak.make_key(key, config.key_cmd) == key and len(key.read_text().strip()) == 64  # kept


def test_the_scenario_table_has_every_fault_with_its_options(capsys):
    want = {
        "delay_stall": (("--delay-ms", "15"), ("--inject-stall", "0.05,5")),
        "loss_delay_stall": (("--loss", "0.1", "--delay-ms", "15"), ("--inject-stall", "0.05,5")),
        "jitter_stall": (("--delay-ms", "10", "--jitter-ms", "8"), ("--inject-stall", "0.05,5")),
        "reorder_dup": (("--reorder", "0.1", "--duplicate", "0.1", "--delay-ms", "10"), ()),
        # the v3-only options come with --protocol 3 (the default command may say --protocol 2)
        "restart": (("--protocol", "3", "--restart-at", "15", "--restart-gap-ms", "150"), ()),
        **{f"tick_{ms}ms": (("--protocol", "3", "--tick-ms", str(ms)), ()) for ms in (1, 2, 4, 8)},
    }
    for name, (emulator, master) in want.items():
        sc = hil_soak.SCENARIOS[name]
        assert (sc.emulator_argv(quick=False), sc.master_args) == (emulator, master), name
        assert name in soak_report.TRACKING_SCENARIOS, name  # judged as a fault the link must tolerate
    assert {n: hil_soak.SCENARIOS[n].tick_ms for n in want if n.startswith("tick")} == {
        "tick_1ms": 1.0, "tick_2ms": 2.0, "tick_4ms": 4.0, "tick_8ms": 8.0}
    assert hil_soak.SCENARIOS["clean"].tick_ms is None
    restart = hil_soak.SCENARIOS["restart"]
    assert restart.restarts_before(hil_soak.FULL_STOP_S, quick=False) == 1
    # --quick keeps its 10 s window: the restart at 15 s would fall outside it, so it restarts at 5 s
    assert restart.emulator_argv(quick=True) == ("--protocol", "3", "--restart-at", "5", "--restart-gap-ms", "150")
    assert restart.restarts_before(hil_soak.QUICK_STOP_S, quick=True) == 1
    assert restart.restarts_before(4.0, quick=True) == 0
    assert hil_soak.SCENARIOS["delay_stall"].emulator_argv(quick=True) == ("--delay-ms", "15")
    with pytest.raises(SystemExit):
        cli.main(["hil-soak", "--help"])
    help_text = "".join(capsys.readouterr().out.split())  # argparse wraps the list anywhere
    assert all(name in help_text for name in hil_soak.SCENARIOS)


@pytest.mark.parametrize("kwargs, change, failed", [
    ({"tick_ms": 4.0}, {"tick_ms": 10.0}, ["driver tick = 4 ms"]),
    ({"tick_ms": 8.0}, {"tick_ms": 4.0}, ["driver tick = 8 ms"]),
    ({"tick_ms": 4.0}, {}, []),
    ({"restarts": 1}, {"restarts": 0}, ["restarts >= 1"]),
    ({"restarts": 1}, {"resumed": 0}, ["resumed >= 1"]),
    ({"restarts": 2}, {"restarts": 2, "resumed": 2}, []),
    ({"restarts": 2}, {}, ["restarts >= 2"]),  # the row says 1 restart, 2 resumes
    ({}, {"meas_violations": {"theta": 0, "theta_dot": 0, "theta_ddot": 0}}, []),
    ({}, {"tau_meas_excess_max_mNm": 0.29}, []),  # 0.29 <= 0.25 + 0.05
    ({}, {"tau_meas_excess_max_mNm": 0.0, "tau_meas_excess_plant_mNm": 0.0}, []),
    ({}, {"tau_meas_excess_max_mNm": 0.06, "tau_meas_excess_plant_mNm": 0.0}, ["tau excess <= plant + 0.05 mN·m"]),
])
def test_the_tick_restart_and_torque_checks_fail_only_when_broken(tmp_path, kwargs, change, failed):
    row = build_row("restart", run_dir=_run_dir(tmp_path), emulator_json=_emu(tmp_path), plant_summary=PLANT)
    row.update(change)
    checks = checks_for(row, **kwargs)
    assert [c.name for c in checks][:6] == TRACKING_CHECKS
    assert [c.name for c in checks if not c.passed] == failed


@pytest.mark.parametrize("key, check, says", [
    ("s_mean", "s_mean >= 0.9·plant", "missing: s_mean (the run's summary.json s_mean)"),
    ("s_plant_mean", "s_mean >= 0.9·plant", "missing: s_plant_mean (the plant reference's summary.json s_mean)"),
    ("err_plant_max_mm", "err_max <= plant + 0.1 mm", "missing: err_plant_max_mm"),
    ("tau_meas_excess_max_mNm", "tau excess <= plant + 0.05 mN·m",
     "missing: tau_meas_excess_max_mNm (the run's summary.json tau_abs_max_mNm and bounds.tau_max_mnm)"),
    ("tau_meas_excess_plant_mNm", "tau excess <= plant + 0.05 mN·m", "missing: tau_meas_excess_plant_mNm"),
    ("tick_ms", "driver tick = 4 ms", "missing: tick_ms"),
    ("restarts", "restarts >= 1", "missing: restarts (run.json link.restarts)"),
    ("resumed", "resumed >= 1", "missing: resumed (run.json link.resumed)"),
])
def test_a_check_without_its_value_fails_and_names_it(tmp_path, key, check, says):
    row = build_row("restart", run_dir=_run_dir(tmp_path), emulator_json=_emu(tmp_path), plant_summary=PLANT)
    assert verdict(checks_for(row, tick_ms=4.0, restarts=1)) == "pass"
    row[key] = None
    bad = [c for c in checks_for(row, tick_ms=4.0, restarts=1) if not c.passed]
    assert [c.name for c in bad] == [check] and bad[0].detail.startswith(says)


def test_measured_violations_missing_in_part_fail_and_say_which(tmp_path):
    summary = json.loads((_run_dir(tmp_path / "a") / "summary.json").read_text())
    summary["violations_measured"] = {"theta": 0, "theta_dot": 0}  # an older report: no theta_ddot
    row = build_row("tick_2ms", run_dir=_run_dir(tmp_path / "b", summary=summary), emulator_json=_emu(tmp_path),
                    plant_summary=PLANT)
    assert row["meas_violations"] == {"theta": 0, "theta_dot": 0, "theta_ddot": None}
    bad = [c for c in checks_for(row) if not c.passed]
    assert [c.name for c in bad] == ["0 measured violations"]
    assert bad[0].detail.startswith("missing: theta_ddot (the run's summary.json violations_measured)")


def test_the_measured_torque_excess_is_the_measured_torque_above_its_bound(tmp_path):
    summary = json.loads((_run_dir(tmp_path / "a") / "summary.json").read_text())
    assert soak_report.tau_meas_excess(summary) == pytest.approx(0.28)  # 1.28 mN·m measured, bound 1.0
    assert soak_report.tau_meas_excess({**summary, "tau_abs_max_mNm": 0.7}) == 0.0  # below the bound: no excess
    assert soak_report.tau_meas_excess({**summary, "bounds": {**BOUNDS, "tau_max_mnm": 1.5}}) == 0.0
    assert soak_report.tau_meas_excess({**summary, "tau_abs_max_mNm": None}) is None
    assert soak_report.tau_meas_excess({k: v for k, v in summary.items() if k != "bounds"}) is None
    assert soak_report.tau_meas_excess(None) is None


def test_missing_link_counters_are_na_and_fail_only_where_judged(tmp_path, saved_figures):
    emu = _emu(tmp_path, tick_ms=4.0, interp_clamps=None, other={"interp_clamps": 9})  # clamps under "other"
    rows = [build_row(name, run_dir=_run_dir(tmp_path / name, link=None), emulator_json=emu, plant_summary=PLANT)
            for name in ("clean", "tick_4ms", "restart")]
    for row in rows:
        assert (row["restarts"], row["resumed"]) == (None, None)
        assert (row["tick_ms"], row["tick_ms_source"], row["interpolation_clamps"]) == (4.0, "emulator", 9)
    clean, tick, restart = rows
    checks = {"clean": checks_for(clean), "tick_4ms": checks_for(tick, tick_ms=4.0),
              "restart": checks_for(restart, restarts=1)}
    assert verdict(checks["clean"]) == "pass" and verdict(checks["tick_4ms"]) == "pass"
    assert checks["tick_4ms"][-1].detail == "4 ms (the emulator's summary: the adapter reported no tick)"
    assert [c.name for c in checks["restart"] if not c.passed] == ["restarts >= 1", "resumed >= 1"]
    md = soak_report.markdown(rows, checks)
    assert "\n| restart | 4 | 12 | 10 | 9 | n/a | n/a |" in md
    assert "| restart | FAIL | restarts >= 1 | FAIL | missing: restarts (run.json link.restarts) |" in md
    assert json.loads(json.dumps(rows))[2]["restarts"] is None  # soak.json: null
    saved_figures.check(soak_report.plot(rows, tmp_path / "soak.png"), axes=4)


def test_the_link_object_is_read_defensively(tmp_path):
    def row_with(link):
        d = tmp_path / str(len(list(tmp_path.iterdir())))
        return build_row("restart", run_dir=_run_dir(d, link=link), emulator_json=_emu(d), plant_summary=PLANT)

    as_text = row_with(json.dumps(LINK))  # the String output itself, not parsed by the master
    assert (as_text["restarts"], as_text["resumed"], as_text["interpolation_clamps"]) == (1, 2, 6)
    garbled = row_with("{not json")
    assert (garbled["restarts"], garbled["interpolation_clamps"], garbled["tick_ms"]) == (None, 3, 10.0)
    odd = row_with({"restarts": "one", "resumed": True, "interp_clamps": -1.5e400})  # wrong types: not numbers
    assert (odd["restarts"], odd["resumed"], odd["interpolation_clamps"]) == (None, None, 3)
    assert soak_report.link_counters({"link": [1, 2]}) is None and soak_report.link_counters(None) is None
    # the master's other forms: {component: counters} when several publish, {"error", "raw"} when unreadable
    assert soak_report.link_counters({"link": {"plant": LINK, "arm": {"restarts": 9}}}) == LINK
    assert soak_report.link_counters({"link": {"adapter": LINK}}) == LINK
    assert soak_report.link_counters({"link": {"a": LINK, "b": LINK}}) is None  # which one is the robot's: unknown
    unreadable = row_with({"error": "plant.link_counters: expected a JSON object", "raw": "[1"})
    assert (unreadable["restarts"], unreadable["resumed"]) == (None, None)
