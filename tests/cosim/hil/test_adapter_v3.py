"""HilAdapter.fmu with protocol v3 through the emulator (``cosim emulate --protocol 3``): a driver
that dies is reconnected, then the link trips and run.json keeps its counters; a driver that
restarts mid-run is resumed and the ``cosim run`` summary line names it.

The helpers (the emulator child, the CSV columns, the bounds) are test_adapter.py's; every run is
loopback-only and a few seconds of simulated time at most.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np

from cosim.core.errors import FmiCallError
from cosim.core.paths import REPO_ROOT

from test_adapter import STOP_S, SYSTEMS, _assert_hard_bounds, _columns, emulator, run_killed_mid_run


# The controller's supervisor is off: after a dead or restarted driver the echo stops advancing
# and the robot is off the old plan, which the supervisor judges as faults; what the controller
# does while the link reconnects, and after, is the controller's. These tests are the link's.
_SUPERVISOR_OFF = ["controller.supervisor=0"]


def test_v3_emulator_killed_mid_run_reconnects_then_trips_and_run_json_keeps_the_counters(project_fmus, tmp_path):
    reconnect_s = 0.3
    csv_path = tmp_path / "out" / "trajectory.csv"
    failure = run_killed_mid_run(project_fmus, tmp_path / "out", [f"plant.reconnect_timeout={reconnect_s}",
                                                                   *_SUPERVISOR_OFF], "--protocol", "3")
    cause = failure.__cause__
    assert isinstance(cause, FmiCallError) and cause.function == "fmi2DoStep" and cause.status == 3  # fmi2Error
    assert any("watchdog tripped" in m and "reconnecting for" in m for m in cause.messages), cause.messages
    # not at the 0.2 s watchdog: a resume once the newest state was resume_after old, then
    # reconnect_timeout of trying, on the link's own clock (how soon after: test_link_v3.py)
    # (the message rounds to the millisecond: a trip 0.3004 s in reads "0.300", so >= here; that it
    # trips only past the timeout is test_link_v3.py's, exactly)
    tried = [float(m) for msg in cause.messages for m in re.findall(r"reconnecting for ([0-9.]+) s", msg)]
    assert tried and tried[0] >= reconnect_s
    c = _columns(csv_path)
    status = c["plant.link_status"]
    last_fresh = int(np.nonzero(status == 0)[0][-1])
    assert set(status[last_fresh + 1:]) == {1, 4} and status[-1] == 4  # stale, then reconnecting to the end
    assert np.array_equal(c["plant.state_valid"][1:] == 0, status[1:] == 4)  # not valid exactly while reconnecting
    link = json.loads((tmp_path / "out" / "run.json").read_text())["link"]
    assert link["protocol"] == 3 and (link["restarts"], link["resumed"]) == (0, 0)
    assert link["reconnecting_steps"] == np.count_nonzero(status == 4) and link["reconnecting_steps"] >= 25
    assert link["stale_samples"] == c["plant.stale_samples"][-1] + 1  # the tripping step's counters


def test_v3_driver_restart_mid_run_is_resumed_and_the_summary_line_names_it(project_fmus, tmp_path):
    summary = tmp_path / "robot.json"
    with emulator(project_fmus, "--protocol", "3", "--restart-at", "0.6", "--restart-gap-ms", "150",
                  "--summary-json", str(summary)) as (_proc, port):
        cmd = [sys.executable, "-m", "cosim", "run", str(SYSTEMS / "test2_hil.toml"), "--fmu-dir", str(project_fmus),
               "--stop-time", str(STOP_S), "--set", f"plant.port={port}", "--out", str(tmp_path / "hil"),
               *[a for o in _SUPERVISOR_OFF for a in ("--set", o)]]
        done = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    line = done.stdout.splitlines()[0]
    assert "restarts=1" in line and "resumed=1" in line and line.endswith("(protocol 3, tick_ms 10)"), line
    run = json.loads((tmp_path / "hil" / "run.json").read_text())
    link = run["link"]
    assert run["status"] == "completed" and (link["restarts"], link["resumed"]) == (1, 1)
    c = _columns(tmp_path / "hil" / "trajectory.csv")
    status = c["plant.link_status"]
    # the 150 ms gap less resume_after (80 ms: stale until then), and the resume's own steps
    assert link["reconnecting_steps"] == np.count_nonzero(status == 4) >= 5
    assert np.array_equal(c["plant.state_valid"][1:] == 0, status[1:] == 4)
    assert np.count_nonzero(status[-30:] == 0) >= 20  # fresh states again in the new session
    _assert_hard_bounds(c)
    robot = json.loads(summary.read_text())
    assert robot["restarts"] == 1 and robot["sessions"] == 2 and robot["foreign_applied"] == 0
