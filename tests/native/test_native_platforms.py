"""TendonMpcNative.fmu on linux64, win64 and aarch64: what it ships, and the same answers everywhere.

The answers: test 2 for 30 s, the controller's commands through our C host built for each platform
(win64 under wine, aarch64 under qemu-aarch64) against the linux64 closed loop
(:mod:`cosim.tools.platform_check`). Measured here: win64 1.4e-14 rad, 2.2e-14 rad/s (mingw-w64's
and wine's libm round sin, cos, tanh, ... differently from glibc in the last bit), aarch64 0; wine about
5 s, qemu about 30 s. Without a platform's tools its tests skip saying what to install (in CI,
where .ci/run installs them, they fail: tests/platform_tools.py).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import zipfile

import pytest

from cosim.packaging import platforms
from cosim.packaging.platforms import PLATFORMS
from tests.platform_tools import require_platform

pytestmark = pytest.mark.slow


def test_the_fmu_ships_each_platform_whose_compiler_is_here(native_fmu):
    for name in PLATFORMS:
        require_platform(name, runner=False)
    with zipfile.ZipFile(native_fmu) as zf:
        binaries = sorted(n for n in zf.namelist() if n.startswith("binaries/"))
    assert binaries == sorted(f"binaries/{p.fmi2_folder}/TendonMpcNative{p.library_suffix}"
                              for p in PLATFORMS.values())
    assert "binaries/aarch64-linux/TendonMpcNative.so" in binaries  # FMI 2.0 has no ARM name: why in platforms.py


def test_a_missing_cross_compiler_leaves_its_platform_out_with_one_log_line(monkeypatch, caplog):
    from cosim.packaging.native_fmu import available_platforms

    missing = dataclasses.replace(PLATFORMS["win64"], compiler="no-such-x86_64-w64-mingw32-gcc")
    monkeypatch.setitem(PLATFORMS, "win64", missing)
    with caplog.at_level(logging.WARNING, logger="cosim.packaging.native_fmu"):
        found = available_platforms(["linux64", "win64"])
    assert [p.name for p in found] == ["linux64"]
    assert [r.getMessage() for r in caplog.records] == [
        "TendonMpcNative.fmu: no win64 binary, no-such-x86_64-w64-mingw32-gcc not found "
        "(Debian: apt-get install gcc-mingw-w64-x86-64)"]


def test_an_unknown_platform_is_refused_by_name():
    with pytest.raises(ValueError, match=r"platform: expected one of \['aarch64', 'linux64', 'win64'\], got 'win32'"):
        platforms.platform("win32")


@pytest.fixture(scope="module")
def reference(native_fmu, project_fmus, tmp_path_factory):
    """Test 2, 30 s, TendonMpcNative + the plant in the linux64 C host."""
    from cosim.tools.platform_check import reference_loop

    work = tmp_path_factory.mktemp("platforms")
    loop, loop_csv = reference_loop(project_fmus, work, stop_time_s=30.0)
    return loop, loop_csv, work, native_fmu


@pytest.mark.parametrize("name", ["linux64", "win64", "aarch64"])
def test_each_platform_gives_the_linux64_commands_over_test2(name, reference, record_property):
    from cosim.tools.platform_check import COMMAND_TOLERANCE_RAD, check_platform, report_line

    require_platform(name)
    loop, loop_csv, work, fmu = reference
    result = check_platform(loop, loop_csv, work, name, fmu)
    record_property("platform_check", report_line(result))
    assert result.passed, report_line(result)
    assert result.rows == 3001
    assert result.max_command_diff <= COMMAND_TOLERANCE_RAD and math.isfinite(result.max_other_diff)
    if name == "linux64":  # the replay itself changes nothing: the same binary gives the loop's bits
        assert result.max_command_diff == 0.0 and result.max_other_diff == 0.0, report_line(result)


def test_ci_installs_every_platforms_tools_and_requires_their_tests():
    from cosim.core.paths import REPO_ROOT

    script = (REPO_ROOT / ".ci" / "run").read_text()
    listed = next(line for line in script.splitlines() if line.startswith("packages=("))
    assert set(platforms.DEBIAN_PACKAGES) <= set(listed.removeprefix("packages=(").rstrip(")").split())
    assert 'COSIM_REQUIRE_PLATFORMS="${COSIM_REQUIRE_PLATFORMS:-1}"' in script


def test_missing_tools_skip_here_and_fail_where_ci_requires_them(monkeypatch):
    # a compiler every machine has ("sh" stands in), a runner none has
    monkeypatch.setitem(PLATFORMS, "aarch64", dataclasses.replace(PLATFORMS["aarch64"], compiler="sh",
                                                                  runners=("no-such-qemu",)))
    monkeypatch.delenv("COSIM_REQUIRE_PLATFORMS", raising=False)
    with pytest.raises(pytest.skip.Exception, match=r"aarch64: no-such-qemu not installed \(Debian: apt-get install "
                                                    r"gcc-aarch64-linux-gnu qemu-user\)"):
        require_platform("aarch64")
    monkeypatch.setenv("COSIM_REQUIRE_PLATFORMS", "1")
    with pytest.raises(pytest.fail.Exception, match="COSIM_REQUIRE_PLATFORMS=1 requires every platform"):
        require_platform("aarch64")
    require_platform("aarch64", runner=False)  # the compiler alone is there: no skip, no failure
