"""``bench --horizons``: the option's parsing and its errors, the per-horizon rows of bench.json
(each timed on a controller of that horizon), and what a user of ``cosim run`` sees when a
horizon is compiled on its first use. No timing is asserted."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import pytest

import fmu_controller.mpc
from cosim.cli import main
from cosim.core.paths import REPO_ROOT
from cosim.tools.bench import run_bench
from cosim.tools.bench_horizons import HORIZON_MAX, HORIZON_MIN, format_horizons, parse_horizons


def test_horizons_parse_as_comma_separated_integers_in_range():
    assert parse_horizons("10,20,30") == (10, 20, 30)
    assert parse_horizons(" 5, 40 ,5") == (5, 40)
    assert (HORIZON_MIN, HORIZON_MAX) == (5, 40)


@pytest.mark.parametrize("text", ["3,abc", "41", "", "10,,20", "4", "10.5", "-10"])
def test_a_bad_horizon_is_an_error_naming_the_option_the_value_and_the_range(text):
    with pytest.raises(ValueError) as err:
        parse_horizons(text)
    message = str(err.value)
    assert message.startswith("--horizons: ") and repr(text) in message and "5..40" in message


def test_the_command_line_rejects_bad_horizons_before_measuring(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--horizons", "3,abc", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--horizons" in err and "'3,abc'" in err and "5..40" in err
    assert not out.exists()


def test_the_bench_times_each_horizon_on_a_controller_of_that_horizon(tmp_path, monkeypatch):
    horizons_built = []

    class RecordingController(fmu_controller.mpc.MpcController):
        def __init__(self, config, *args, **kwargs):
            horizons_built.append(config.horizon)
            super().__init__(config, *args, **kwargs)

    monkeypatch.setattr(fmu_controller.mpc, "MpcController", RecordingController)
    lines: list[str] = []
    out = tmp_path / "bench.json"
    result = run_bench(out, steps=5, nlp_steps=3, warmup_steps=1, backends=("daqp",), measure_rss=False,
                       horizons=(5, 10), echo=lines.append)
    data = json.loads(out.read_text())
    by_horizon = data["mpc_step_us_by_horizon"]
    assert list(by_horizon) == ["5", "10"] and result["mpc_step_us_by_horizon"] == by_horizon
    for row in by_horizon.values():
        assert set(row) == {"median", "p90", "p99", "max"} and 0 < row["median"] <= row["p99"] <= row["max"]
    assert horizons_built[-2:] == [5, 10]  # the backend row and the NLP reference come first, at N = 10
    assert format_horizons(by_horizon)[1:] == [line for line in lines if line.startswith("N = ")]
    assert any(line.startswith("N = 10 ") and line.endswith("x1.00") for line in lines)
    plain = run_bench(tmp_path / "plain.json", steps=3, nlp_steps=3, warmup_steps=1, backends=("daqp",),
                      measure_rss=False, echo=lambda _: None)
    assert plain["mpc_step_us_by_horizon"] is None
    with pytest.raises(ValueError, match=r"horizons: expected integers in 5\.\.40"):
        run_bench(tmp_path / "x.json", steps=3, nlp_steps=3, warmup_steps=1, horizons=(50,), measure_rss=False,
                  echo=lambda _: None)


def test_cosim_run_shows_the_compile_of_a_new_horizon_with_its_cache(project_fmus, tmp_path):
    """On stderr as the user sees it (live, from the controller's logging) and in the FMU log."""
    cache = tmp_path / "cold-cache"
    (tmp_path / "test1.toml").write_text((REPO_ROOT / "systems" / "test1.toml").read_text())
    for fmu in ("TendonMpc.fmu", "MicroIgesPlant.fmu"):  # found next to the system file
        (tmp_path / fmu).symlink_to(project_fmus / fmu)
    env = dict(os.environ, TENDON_MPC_CACHE_DIR=str(cache), PYTHONPATH=str(REPO_ROOT))
    cmd = [sys.executable, "-m", "cosim", "-v", "run", str(tmp_path / "test1.toml"), "--out", str(tmp_path / "run"),
           "--stop-time", "0.05", "--set", "controller.N=5"]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    lines = [line for line in done.stderr.splitlines() if line.startswith("WARNING fmu_controller.")]
    start = [i for i, line in enumerate(lines) if "compiling the controller core's horizon N = 5" in line]
    end = [i for i, line in enumerate(lines)
           if re.search(r"compiled the controller core's horizon N = 5 in \d+\.\d s", line)]
    assert len(start) == len(end) == 1 and start[0] < end[0], done.stderr
    assert f"(cache: {cache})" in lines[start[0]] and f"(cache: {cache})" in lines[end[0]]
    assert any(p.name.startswith("nm_horizon_5_") for p in cache.iterdir())
    # The FMU's own log has them too (status OK: the master shows those only with -v, as DEBUG).
    assert any("controller [OK] compiling the controller core's horizon N = 5" in line
               for line in done.stderr.splitlines())
