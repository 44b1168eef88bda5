"""A co-simulation killed with SIGKILL mid-run leaves a readable log and a status that says so.

``python -m cosim run systems/plant_demo.toml`` runs in a child process with a long stop time;
once its trajectory.csv has a few hundred rows the child is killed (no handler, no flush, no
cleanup can run). Every row that ends in a newline must be complete (all columns, numbers,
consecutive steps t_k = k·0.01 s); only the last line may be cut (SIGKILL can stop the write in
progress between pages), and then it has no newline and the trajectory reader drops it. run.json
must still say "running".
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import signal
import subprocess
import sys
import time

import pytest

from cosim.core.paths import REPO_ROOT
from cosim.core.records import RUN_JSON, TRAJECTORY_CSV
from cosim.paper.trajectory import read_trajectory

pytestmark = pytest.mark.reliability

ROWS_BEFORE_KILL = 300
STOP_TIME_S = 600.0  # 60000 steps: far more than the child gets to run
TIMEOUT_S = 90.0


def _data_rows(path) -> int:
    try:
        with open(path, "rb") as f:
            return max(f.read().count(b"\n") - 1, 0)
    except FileNotFoundError:
        return 0


def test_a_killed_run_keeps_complete_rows_and_says_running(project_fmus, tmp_path):
    out = tmp_path / "run"
    child = subprocess.Popen(
        [sys.executable, "-m", "cosim", "run", str(REPO_ROOT / "systems" / "plant_demo.toml"), "--out", str(out),
         "--fmu-dir", str(project_fmus), "--stop-time", str(STOP_TIME_S), "--quiet"],
        cwd=REPO_ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + TIMEOUT_S
        while _data_rows(out / TRAJECTORY_CSV) < ROWS_BEFORE_KILL:
            assert child.poll() is None, f"the run ended before it was killed: {child.stderr.read()[-2000:]!r}"
            assert time.monotonic() < deadline, "the run did not write its rows in time"
            time.sleep(0.05)
        os.kill(child.pid, signal.SIGKILL)
        assert child.wait(timeout=30) == -signal.SIGKILL
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        child.stderr.close()

    status = json.loads((out / RUN_JSON).read_text())
    assert status["status"] == "running"
    assert status["n_steps"] == round(STOP_TIME_S / 0.01)

    with (out / TRAJECTORY_CSV).open(newline="") as f:
        content = f.read()
    rows = list(csv.reader(io.StringIO(content, newline="")))
    if not content.endswith("\n"):  # the row being written when the kill came
        rows = rows[:-1]
    header, data = rows[0], rows[1:]
    assert header[0] == "time [s]" and "plant.theta_W [rad]" in header and "command.theta_cmd_W [rad]" in header
    assert ROWS_BEFORE_KILL <= len(data) < status["n_steps"] + 1
    for k, row in enumerate(data):
        assert len(row) == len(header), f"row {k} has {len(row)} of {len(header)} columns"
        values = [float(cell) for cell in row]
        assert values[0] == k * 0.01  # t_k from the step counter, every step present
        assert all(math.isfinite(v) for v in values), f"row {k}"
    traj = read_trajectory(out / TRAJECTORY_CSV)  # what every report reads: exactly those rows
    assert traj.n_rows == len(data) and traj.time_s[-1] == (len(data) - 1) * 0.01
