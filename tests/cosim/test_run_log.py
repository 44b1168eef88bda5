"""trajectory.csv: one write(2) per row (so a SIGKILL leaves only whole rows), the cell formats."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import pytest

from cosim.core import run_log
from cosim.core.records import Column, RunInfo
from cosim.paper.tracking_report import read_trajectory

COLUMNS = (Column(component="controller", variable="xi", unit="1", type="Real"),
           Column(component="controller", variable="status", unit="1", type="Integer"),
           Column(component="plant", variable="cmd_valid", unit="1", type="Boolean"),
           Column(component="controller", variable="fault_reason", unit="1", type="String"))


def _info(tmp_path: Path) -> RunInfo:
    return RunInfo(system=None, columns=COLUMNS, n_steps=3, step_s=0.01, out_dir=tmp_path)  # type: ignore[arg-type]


def test_every_row_reaches_the_file_in_one_write_call(tmp_path, monkeypatch):
    writes: list[bytes] = []
    real_write = os.write

    def spy(fd: int, data: bytes) -> int:
        writes.append(bytes(data))
        return real_write(fd, data)

    monkeypatch.setattr(run_log.os, "write", spy)
    log = run_log.CsvLog(tmp_path / "t.csv")
    log.on_start(_info(tmp_path))
    rows = [(0.0, [0.1, 0, False, ""]), (0.01, [1 / 3, 6, True, 'tracking error 2.31 mm > 2 mm, "x" at t = 0.01 s']),
            (0.02, [1e-300, -1, 1, "line\nbreak"])]
    for k, (t, values) in enumerate(rows):
        log.on_step(k, t, values)
    log.on_end(None)  # type: ignore[arg-type]
    assert len(writes) == 1 + len(rows)  # the header, then exactly one call per row
    with (tmp_path / "t.csv").open(newline="") as f:
        parsed = list(csv.reader(f))
    assert [b.count(b"\n") for b in writes[:3]] == [1, 1, 1] and all(w.endswith(b"\n") for w in writes)
    assert parsed[0] == ["time [s]", "controller.xi [1]", "controller.status [1]", "plant.cmd_valid [1]",
                         "controller.fault_reason [1]"]
    assert parsed[1] == ["0.0", "0.1", "0", "0", ""]
    assert parsed[2] == ["0.01", repr(1 / 3), "6", "1", 'tracking error 2.31 mm > 2 mm, "x" at t = 0.01 s']
    assert parsed[3] == ["0.02", "1e-300", "-1", "1", "line\nbreak"]
    traj = read_trajectory(tmp_path / "t.csv")  # the report reads text columns aside, numbers exactly
    assert traj.columns["controller.xi"].tolist() == [0.1, 1 / 3, 1e-300]
    assert "controller.fault_reason" not in traj.columns
    assert traj.text["controller.fault_reason"][1].startswith("tracking error 2.31 mm > 2 mm, ")


def test_a_short_write_is_an_error_not_a_silent_partial_row(tmp_path, monkeypatch):
    log = run_log.CsvLog(tmp_path / "t.csv")
    log.on_start(_info(tmp_path))
    monkeypatch.setattr(run_log.os, "write", lambda fd, data: len(data) // 2)
    with pytest.raises(OSError, match=r"t\.csv: wrote \d+ of \d+ bytes of a row \(disk full\?\)"):
        log.on_step(0, 0.0, [0.1, 0, False, ""])


def test_unknown_column_type_is_refused():
    with pytest.raises(ValueError, match=r"CSV column type: expected one of \[.*'Real'.*\], got 'Complex'"):
        run_log.row_format(["Real", "Complex"])
