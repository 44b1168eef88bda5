"""``cosim cross-check``: the FMI compatibility files of our FMUs, checked by fmpy's own validator,
and references that are what the FMUs do (each equals the closed loop its inputs came from).

Cost: two 0.1 s closed loops and four FMU replays, each in a child process (~25 s on 2 cores).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from cosim.cli import main

STOP_S = 0.1


@pytest.fixture(scope="module")
def written(project_fmus, native_fmu, native3_fmu, tmp_path_factory):
    from cosim.tools.cross_check import write_cross_check

    out = tmp_path_factory.mktemp("cross_check")
    return out, write_cross_check(out, fmu_dir=project_fmus, stop_time_s=STOP_S)


def _read(path: Path) -> dict[str, list[list[float]]]:
    """A cross-check CSV: column -> rows, each a list of values (an FMI 3.0 array's cell has several)."""
    with path.open() as f:
        rows = list(csv.reader(f))
    return {name: [[float(x) for x in row[i].split()] for row in rows[1:]] for i, name in enumerate(rows[0])}


def test_fmpy_finds_no_problem(written):
    from fmpy.cross_check.validate_vendor_repo import validate_repo, validate_test_fmu

    out, result = written
    fmu_count, result_count, problems = validate_repo(str(out))
    assert problems == [] and fmu_count == 4 and result_count == 0
    # validate_repo looks only at FMI 1.0 and 2.0 folders: the FMI 3.0 one is checked alone
    assert validate_test_fmu(str(result.folders["TendonMpcNative3"])) == []
    assert set(result.folders) == {"TendonMpc", "TendonMpcNative", "TendonMpcNative3", "MicroIgesPlant"}
    assert set(result.left_out) == {"HilAdapter"}
    for name, folder in result.folders.items():
        assert (folder / f"{name}.fmu").stat().st_size < 10e6
        assert {p.name for p in folder.iterdir()} == {f"{name}.fmu", f"{name}_in.csv", f"{name}_ref.csv",
                                                      f"{name}_ref.opt", "ReadMe.md", "LICENSE.txt"}
    assert str(result.folders["TendonMpcNative3"]).endswith("fmus/3.0/cs/x86_64-linux/tendon-mpc-cosim/0.1.0/"
                                                            "TendonMpcNative3")


def test_each_reference_is_its_closed_loop(written):
    _out, result = written
    rows = round(STOP_S / 0.01) + 1
    for name, role in (("TendonMpc", "controller"), ("TendonMpcNative", "controller"),
                       ("MicroIgesPlant", "plant")):
        ref, loop = _read(result.folders[name] / f"{name}_ref.csv"), result.loops[role]
        assert len(ref["time"]) == rows
        columns = [c for c in ref if c != "time"]
        assert len(columns) > 20
        # from the first step on; at t = 0 the loop's controller held the plant's outputs from before
        # the plant's initialization, the FMU alone the first input row (below)
        worst = max(float(np.max(np.abs(np.ravel(ref[c])[1:] - loop[f"{role}.{c}"][1:rows]))) for c in columns)
        assert worst <= 1e-9, name
        if role == "controller":
            held = _read(result.folders[name] / f"{name}_in.csv")
            assert [ref[f"theta_cmd_{m}"][0] for m in ("R", "e1", "e2", "W", "j1")] == [
                held[f"theta_{m}"][0] for m in ("R", "e1", "e2", "W", "j1")]
    # the loop moved: the plant is not at rest in its reference
    assert np.ptp(np.ravel(_read(result.folders["MicroIgesPlant"] / "MicroIgesPlant_ref.csv")["theta_W"])) > 1e-3


def test_the_fmi3_reference_is_the_fmi2_ones_as_arrays(written):
    from fmpy import read_model_description

    from cosim.core.interface import read_interface

    _out, result = written
    fmu3 = result.folders["TendonMpcNative3"] / "TendonMpcNative3.fmu"
    two = _read(result.folders["TendonMpcNative"] / "TendonMpcNative_ref.csv")
    three = _read(result.folders["TendonMpcNative3"] / "TendonMpcNative3_ref.csv")
    vr_of = {v.name: v.valueReference for v in read_model_description(str(fmu3)).modelVariables}
    scalars = read_interface(fmu3).variables.values()
    checked = 0
    for column, values in three.items():
        if column == "time":
            continue
        for v in (v for v in scalars if v.value_reference == vr_of[column]):  # its elements
            assert [row[v.element] for row in values] == [row[0] for row in two[v.name]], v.name
            checked += 1
    assert checked == len(two) - 1  # every FMI 2.0 output column, once
    assert len(three) < len(two) and len(three["plan_theta"][0]) == 80
    in_header = (result.folders["TendonMpcNative3"] / "TendonMpcNative3_in.csv").read_text().splitlines()[0]
    assert in_header == "time,theta,theta_dot,tau,state_valid,applied_step,applied_point"


def test_the_command_line(project_fmus, tmp_path, capsys, monkeypatch):
    """The command's options reach write_cross_check and each folder is printed (the work itself: above)."""
    import cosim.tools.cross_check as cc

    seen = {}

    def fake(out, *, fmu_dir, stop_time_s):
        seen.update(out=out, fmu_dir=fmu_dir, stop_time_s=stop_time_s)
        return cc.CrossCheckResult(folders={"M": tmp_path / "m"}, left_out={"HilAdapter": "why"})

    monkeypatch.setattr(cc, "write_cross_check", fake)
    assert main(["cross-check", "--out", str(tmp_path), "--fmu-dir", str(project_fmus), "--stop-time", "0.3"]) == 0
    assert seen == {"out": tmp_path, "fmu_dir": project_fmus, "stop_time_s": 0.3}
    assert capsys.readouterr().out.splitlines() == [f"wrote {tmp_path / 'm'}", "left out HilAdapter: why"]


def test_a_bad_stop_time_is_refused(tmp_path):
    from cosim.core.errors import ConfigError
    from cosim.tools.cross_check import write_cross_check

    with pytest.raises(ConfigError, match="--stop-time: expected a multiple of 0.01 s"):
        write_cross_check(tmp_path, fmu_dir=tmp_path, stop_time_s=0.015)
