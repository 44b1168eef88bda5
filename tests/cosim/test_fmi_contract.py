"""The FMI contract of every FMU of the project, as docs/pages/reference/fmus.md ("The FMI contract") states it.

- fmi2Instantiate with another fmuGUID than the modelDescription's returns NULL and logs a line
  naming the expected and the given GUID (both FMI layers: fmi2_pyslave.c and nm_fmi2.c).
- After a rejected initialization every step fails with fmi2Error, and so does a step of another
  size than the fixed 10 ms (FMI 2.0.4 fmi2DoStep: fmi2Discard is "computed successfully only a
  subinterval of the communication step"; a refused step computes nothing). A rounding-sized
  step is a no-op with fmi2OK.
- The two controller FMUs say it with the same statuses and the same words.
"""

from __future__ import annotations

import zipfile

import pytest

from cosim.packaging.fmu_binary import GUID_FILE
from tests.native.test_native_fmu import Slave

FMUS = ("TendonMpc", "TendonMpcNative", "MicroIgesPlant", "HilAdapter")
#: A parameter value each FMU rejects at exitInitializationMode (the HIL adapter's needs a robot).
INVALID = {"TendonMpc": {"N": 0}, "TendonMpcNative": {"N": 0}, "MicroIgesPlant": {"friction_scale": -1.0}}
WRONG_GUID = "{0badc0de-0000-4000-8000-000000000000}"


def _unzip(project_fmus, name: str, tmp_path):
    fmu = project_fmus / f"{name}.fmu"
    if not fmu.is_file():
        pytest.skip(f"{name}.fmu is not built here (no C compiler)")
    with zipfile.ZipFile(fmu) as zf:
        zf.extractall(tmp_path / name)
    return tmp_path / name


@pytest.mark.parametrize("name", FMUS)
def test_a_wrong_guid_fails_instantiate_with_a_line_naming_both(name, project_fmus, tmp_path):
    unzip = _unzip(project_fmus, name, tmp_path)
    expected = (unzip / GUID_FILE).read_text().strip()
    bad = Slave(unzip, guid=WRONG_GUID, instantiate=False)
    assert not bad.instantiate()
    errors = [text for status, category, text in bad.log if status == 3 and category == "logStatusError"]
    assert len(errors) == 1, bad.log
    assert f"fmuGUID: expected {expected}" in errors[0] and f"got {WRONG_GUID}" in errors[0]
    good = Slave(unzip, instantiate=False)  # the modelDescription's own GUID
    assert good.instantiate() and not [e for e in good.log if e[0] >= 2]
    good.free()


def _refusals(slave: Slave) -> list[tuple[int, str]]:
    """(status, last log line) of a 10 ms step, a 20 ms step and a 6.2e-14 s step at t = 0."""
    out = []
    for h in (0.01, 0.02, 6.2e-14):
        n = len(slave.log)
        status = slave.status(slave.fmu.doStep, 0.0, h)
        out.append((status, slave.log[-1][2] if len(slave.log) > n else ""))
    return out


@pytest.mark.parametrize("name", INVALID)
def test_after_a_rejected_initialization_every_step_fails_with_fmi2error(name, project_fmus, tmp_path):
    s = Slave(_unzip(project_fmus, name, tmp_path))
    try:
        s.set(**INVALID[name])
        assert s.init() == 3
        steps = _refusals(s)
        assert [st for st, _ in steps] == [3, 3, 3]
        assert all(text.startswith("do_step: ") and text.endswith("step at t = 0.0 s refused") for _, text in steps)
    finally:
        s.free()


@pytest.mark.parametrize("name", INVALID)
def test_a_step_of_another_size_fails_with_fmi2error_and_a_rounding_step_is_a_no_op(name, project_fmus, tmp_path):
    s = Slave(_unzip(project_fmus, name, tmp_path))
    try:
        assert s.init() == 0
        (ok, _), (wrong, text), (noop, noop_text) = _refusals(s)
        assert (ok, wrong, noop) == (0, 3, 0)
        assert text.startswith("do_step: step_size: expected 0.01 s (the ") and "got 0.02 s" in text
        assert "taken as a no-op" in noop_text
    finally:
        s.free()


def test_both_controllers_refuse_in_the_same_words(project_fmus, tmp_path):
    said = {}
    for name in ("TendonMpc", "TendonMpcNative"):
        for rejected in (False, True):
            s = Slave(_unzip(project_fmus, name, tmp_path / str(rejected)))
            try:
                if rejected:
                    s.set(N=0)
                s.init()
                said[name, rejected] = (s.log[-1] if rejected else None, _refusals(s))
            finally:
                s.free()
    for rejected in (False, True):
        assert said["TendonMpc", rejected] == said["TendonMpcNative", rejected]
