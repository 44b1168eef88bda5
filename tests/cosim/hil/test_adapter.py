"""HilAdapter.fmu: the plant FMU's interface, the same checks passed, and closed loops through the emulator.

The robot is ``python -m cosim emulate --port 0`` in a child process (its port read back from
its first line); every run is loopback-only and a few seconds of simulated time at most. Runs
with a key use a fresh 0600 key file in a temp dir, given to both sides.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import FMU2Slave

sys.path.insert(0, str(Path(__file__).parents[1] / "fixtures"))

from cosim_fixture_clock import FakeClock  # noqa: E402
from fmu_failure_probe import fail_then_free  # noqa: E402  (tests/: on sys.path through its conftest)
from fmu_initial_dependencies import check  # noqa: E402

from cosim.core.errors import FmiCallError, RunFailed
from cosim.core.paths import REPO_ROOT
from cosim.packaging.fmu_build import validate
from cosim.hil.keys import write_key_file
from cosim.core.master import run_system
from cosim.core.system import load_system
from plant_models import plant_spec
from plant_models.kinematics import tip_position_np
from plant_models.params import MOTOR_NAMES, STEP_S

SYSTEMS = REPO_ROOT / "systems"
BOUNDS = {"theta": (280.0, 55.0, 47.0, 74.0, 74.0), "theta_dot": 100.0, "theta_ddot": 100.0}  # test 2


@contextlib.contextmanager
def emulator(fmu_dir: Path, *args: str) -> Iterator[tuple[subprocess.Popen, int]]:
    # version 2 unless the args say otherwise (the last --protocol wins): the tests that compare with
    # the plant FMU's step semantics (a command jump reached in one tick) are version 2's
    proc = subprocess.Popen([sys.executable, "-m", "cosim", "emulate", "--port", "0", "--protocol", "2",
                             "--fmu", str(fmu_dir / "MicroIgesPlant.fmu"), *args],
                            cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("emulator listening on 127.0.0.1:"), line + proc.stderr.read()
        yield proc, int(line.rsplit(":", 1)[1])
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=10)


@pytest.fixture(scope="module")
def robot(project_fmus, tmp_path_factory):
    summary = tmp_path_factory.mktemp("robot") / "summary.json"
    with emulator(project_fmus, "--summary-json", str(summary)) as (proc, port):
        yield port
    out = proc.stdout.read()
    assert proc.returncode == 0 and "emulator stopped:" in out  # SIGTERM stops it cleanly
    counters = json.loads(summary.read_text())  # written at exit too
    assert counters["sessions"] >= 1 and counters["ticks"] > 0 and counters["auth_dropped"] == 0


@pytest.fixture
def key_file(tmp_path) -> Path:
    return write_key_file(tmp_path / "hil.key")


def _variables(fmu: Path) -> dict:
    return {v.name: v for v in read_model_description(str(fmu)).modelVariables}


def test_the_adapter_declares_every_plant_variable_identically_and_adds_no_inputs(project_fmus):
    plant, adapter = _variables(project_fmus / "MicroIgesPlant.fmu"), _variables(project_fmus / "HilAdapter.fmu")
    key = lambda v: (v.causality, v.variability, v.type, v.unit, v.declaredType.name if v.declaredType else None)  # noqa: E731
    assert {n: key(v) for n, v in plant.items()} == {n: key(adapter[n]) for n in plant}
    extra = {n: v.causality for n, v in adapter.items() if n not in plant}
    assert set(extra.values()) == {"parameter", "output"}
    assert {"host", "port", "reply_timeout", "watchdog_timeout", "connect_timeout", "key_file", "link_status",
            "stale_samples", "rtt", "dropped_packets", "auth_dropped", "truth_available", "protocol", "resume_after",
            "reconnect_timeout", "link_counters"} <= set(extra)
    assert adapter["protocol"].start == "0" and adapter["resume_after"].start == "0.08"
    assert adapter["reconnect_timeout"].unit == "s" and adapter["link_counters"].type == "String"
    assert adapter["host"].start == "127.0.0.1" and adapter["rtt"].unit == "ms" and adapter["key_file"].start == ""
    assert adapter["key_file"].type == "String" and adapter["auth_dropped"].type == "Integer"
    md = read_model_description(str(project_fmus / "HilAdapter.fmu"))
    assert md.coSimulation.canHandleVariableCommunicationStepSize is False
    assert math.isclose(float(md.defaultExperiment.stepSize), STEP_S)


class _Instance:
    """An initialised FMU instance through fmpy's low-level API; never freed (pythonfmu)."""

    def __init__(self, fmu: Path, tmp: Path, parameters: dict) -> None:
        md = read_model_description(str(fmu))
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        self.types = {v.name: v.type for v in md.modelVariables}
        self.fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(str(fmu), str(tmp)),
                             modelIdentifier=md.coSimulation.modelIdentifier, instanceName="plant")
        self.fmu.instantiate(loggingOn=False)
        self.fmu.setupExperiment(startTime=0.0)
        self.fmu.enterInitializationMode()
        for name, value in parameters.items():
            if self.types[name] == "Integer":
                self.fmu.setInteger([self.vr[name]], [value])
            elif self.types[name] == "String":
                self.fmu.setString([self.vr[name]], [value])
            else:
                self.fmu.setReal([self.vr[name]], [value])
        self.fmu.exitInitializationMode()

    def real(self, names) -> list[float]:
        return self.fmu.getReal([self.vr[n] for n in names])


@pytest.mark.parametrize("which", ["MicroIgesPlant", "HilAdapter"])
def test_both_implementations_pass_the_same_checks(which, project_fmus, robot, tmp_path):
    fmu = project_fmus / f"{which}.fmu"
    assert validate(fmu) == []
    params = {"theta0_W": 20.0, "theta0_e1": -5.0} | ({"port": robot} if which == "HilAdapter" else {})
    inst = _Instance(fmu, tmp_path, params)
    outputs = list(plant_spec.REAL_OUTPUT_NAMES)
    assert inst.real(["theta_W", "theta_e1"]) == pytest.approx([20.0, -5.0], abs=1e-9)  # the start posture
    cmd = [inst.vr[n] for n in plant_spec.THETA_CMD_NAMES]
    inst.fmu.setReal(cmd, [0.0, -5.0, 0.0, 20.5, 0.0])
    t0 = time.monotonic()
    for k in range(30):
        time.sleep(max(0.0, t0 + k * STEP_S - time.monotonic()))  # real time, as the robot needs
        inst.fmu.doStep(currentCommunicationPoint=k * STEP_S, communicationStepSize=STEP_S)
        assert all(math.isfinite(v) for v in inst.real(outputs))
    assert inst.real(["theta_W"])[0] == pytest.approx(20.5, abs=0.05)  # the servo went to the command
    before = inst.real(outputs)
    with pytest.raises(FMICallException, match="status 3"):  # fmi2Error: plant_models.fixed_step
        inst.fmu.doStep(currentCommunicationPoint=30 * STEP_S, communicationStepSize=0.02)
    assert inst.real(outputs) == before  # nothing moved on the refused step
    inst.fmu.doStep(currentCommunicationPoint=30 * STEP_S, communicationStepSize=STEP_S)
    after = inst.real(outputs) + inst.fmu.getInteger([inst.vr[n] for n in ("applied_step", "applied_point")])
    inst.fmu.doStep(currentCommunicationPoint=31 * STEP_S, communicationStepSize=6.2e-14)  # an importer's last step
    assert inst.real(outputs) + inst.fmu.getInteger([inst.vr[n] for n in ("applied_step", "applied_point")]) == after
    inst.fmu.terminate()


@pytest.mark.parametrize("which", ["MicroIgesPlant", "HilAdapter"])
def test_both_implementations_hold_while_cmd_valid_is_false(which, project_fmus, robot, tmp_path):
    params = {"theta0_W": 20.0} | ({"port": robot} if which == "HilAdapter" else {})
    inst = _Instance(project_fmus / f"{which}.fmu", tmp_path, params)
    assert inst.fmu.getBoolean([inst.vr["state_valid"]]) == [True]
    cmd = [inst.vr[n] for n in plant_spec.THETA_CMD_NAMES]
    inst.fmu.setReal(cmd, [0.0, 0.0, 0.0, 21.0, 0.0])
    t0, k = time.monotonic(), 0
    for valid in (False, True):
        inst.fmu.setBoolean([inst.vr["cmd_valid"]], [valid])
        for _ in range(30):
            time.sleep(max(0.0, t0 + k * STEP_S - time.monotonic()))  # real time, as the robot needs
            inst.fmu.doStep(currentCommunicationPoint=k * STEP_S, communicationStepSize=STEP_S)
            k += 1
        expected = 21.0 if valid else 20.0  # not valid: no command, the motors hold where they stand
        assert inst.real(["theta_W"])[0] == pytest.approx(expected, abs=0.05), valid
    assert inst.fmu.getInteger([inst.vr["rejected_commands"]]) == [0]  # holding is not a rejection


def test_initial_outputs_depend_on_no_input_as_the_model_description_says(project_fmus, robot):
    """A session per case with the emulator: perturbing any input during initialization changes
    no output; the first state comes from the robot, which sees no input before the first step.
    Torque noise off: the first state may be the robot's next tick (a new noise sample) instead of
    the one HELLO found; at rest at theta0 every tick is the same state without noise."""
    # The link's counters and round trip follow the wall clock (a datagram late on a loaded
    # machine is dropped), not the inputs: left out of the perturbation check.
    timing = ("rtt", "dropped_packets", "auth_dropped", "stale_samples", "link_status", "link_counters",
              "sample_time")  # the robot's clock: a newer state may come between the two initializations
    problems, noisy = check(str(project_fmus / "HilAdapter.fmu"), parameters={"port": robot, "tau_noise_scale": 0.0},
                            wall_clock=timing)
    assert problems == [] and noisy <= set(timing)


def test_no_robot_fails_initialisation(project_fmus, tmp_path):
    system = load_system(SYSTEMS / "test2_hil.toml", fmu_dir=project_fmus, stop_time_s=0.05,
                         overrides=["plant.port=9", "plant.connect_timeout=0.2"])
    with pytest.raises(RunFailed) as err:
        run_system(system, tmp_path / "out")
    cause = err.value.__cause__
    assert isinstance(cause, FmiCallError) and cause.component == "plant"
    assert cause.function == "fmi2ExitInitializationMode" and cause.status == 3  # fmi2Error
    messages = " ".join(cause.messages)
    assert "robot link: no STATE from the robot at 127.0.0.1:9 within 0.2 s" in messages
    assert "unknown error" not in messages and err.value.result.steps == 0


def _fail_initialization_then_free(fmu: str) -> tuple[int, str]:
    """The failed exitInitializationMode (no robot at port 9) in a fresh interpreter, then
    terminate and free the instance and end the process normally (unload handlers and all)."""
    return fail_then_free(fmu, "HilAdapter", """
        s.setInteger([vr["port"]], [9])
        s.setReal([vr["connect_timeout"]], [0.1])
        s.exitInitializationMode()
    """)


def test_a_failed_initialisation_leaves_a_process_that_frees_the_instance_and_exits_cleanly(project_fmus):
    """Freeing an instance whose initialization failed, then a normal process exit (pythonfmu
    0.7.0's library freed the Python objects twice there: plant_models.fmi_failure); 3 runs,
    each must exit 0."""
    for _ in range(3):
        code, out = _fail_initialization_then_free(str(project_fmus / "HilAdapter.fmu"))
        assert code == 0 and "FAILED fmi2ExitInitializationMode failed with status 3 (error)" in out \
            and "FREED" in out, out


def test_a_key_file_open_to_others_fails_the_run_at_initialisation_naming_it(project_fmus, tmp_path, key_file):
    key_file.chmod(0o640)
    system = load_system(SYSTEMS / "test2_hil.toml", fmu_dir=project_fmus, stop_time_s=0.05,
                         overrides=["plant.port=9", f"plant.key_file='{key_file}'"])
    with pytest.raises(RunFailed) as err:
        run_system(system, tmp_path / "out")
    messages = " ".join(err.value.__cause__.messages)
    assert f"invalid parameter: key file {key_file} has mode 0640" in messages and "chmod 600" in messages
    assert err.value.result.steps == 0


@pytest.mark.parametrize("override, needle", [
    ("plant.protocol=4", "invalid parameter: protocol: expected 0 (auto), 2 or 3, got 4"),
    ("plant.resume_after=-0.5", "invalid parameter: resume_after: expected a positive number of seconds, got -0.5"),
    ("plant.reconnect_timeout=0", "invalid parameter: reconnect_timeout: expected a positive number of seconds, "
                                  "got 0.0"),
    ("plant.reply_timeout=-1", "invalid parameter: reply_timeout: expected a positive number of seconds, got -1.0"),
])
def test_an_invalid_link_parameter_fails_at_initialisation_naming_it(project_fmus, tmp_path, override, needle):
    system = load_system(SYSTEMS / "test2_hil.toml", fmu_dir=project_fmus, stop_time_s=0.05,
                         overrides=["plant.port=9", override])
    with pytest.raises(RunFailed) as err:
        run_system(system, tmp_path / "out")
    assert needle in " ".join(err.value.__cause__.messages) and err.value.result.steps == 0


def test_no_key_file_for_a_robot_off_loopback_fails_at_initialisation(project_fmus, tmp_path):
    system = load_system(SYSTEMS / "test2_hil.toml", fmu_dir=project_fmus, stop_time_s=0.05,
                         overrides=["plant.host='192.0.2.1'", "plant.port=47810"])  # TEST-NET: nothing is sent
    with pytest.raises(RunFailed) as err:
        run_system(system, tmp_path / "out")
    messages = " ".join(err.value.__cause__.messages)
    assert "no key file, but the link 0.0.0.0 <-> 192.0.2.1 is not loopback-only" in messages
    assert "python -m cosim hil-key F" in messages and err.value.result.steps == 0


def _columns(path: Path) -> dict[str, np.ndarray]:
    """The numeric columns of a run's CSV by variable name (text columns, such as the controller's
    String output fault_reason, are left out)."""
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    out = {}
    for i, h in enumerate(rows[0]):
        try:
            out[h.split(" ")[0]] = np.array([float(r[i]) for r in rows[1:]])
        except ValueError:
            continue
    return out


def _assert_hard_bounds(c: dict[str, np.ndarray]) -> None:
    for j, m in enumerate(MOTOR_NAMES):
        assert np.all(np.abs(c[f"controller.theta_cmd_{m}"]) <= BOUNDS["theta"][j] * (1 + 1e-9))
        assert np.all(np.abs(c[f"controller.theta_dot_cmd_{m}"]) <= BOUNDS["theta_dot"] * (1 + 1e-9))
        assert np.all(np.abs(c[f"controller.theta_ddot_cmd_{m}"]) <= BOUNDS["theta_ddot"] * (1 + 1e-9))


def _tracking_error_mm(c: dict[str, np.ndarray]) -> np.ndarray:
    theta = np.stack([c[f"plant.theta_{m}"] for m in MOTOR_NAMES], axis=1)[1:]
    p_ref = np.stack([c[f"controller.p_ref_{a}"] for a in "xyz"], axis=1)[1:]
    return np.linalg.norm(tip_position_np(theta) - p_ref, axis=1) * 1e3


STOP_S = 1.5


# (A 4 ms driver tick is test_link_v3's, on a stand-in plant: the emulator stepping the plant FMU
# every 4 ms in Python misses ticks on a loaded machine (measured: 44 of 375 in one run at load 4 on
# 2 cores, and the controller's supervisor then stopped the run), which this comparison would judge.)
@pytest.mark.parametrize("version", [2, 3])
def test_closed_loop_test2_through_the_emulator_matches_the_plant_fmu_run(project_fmus, tmp_path, version):
    ref = run_system(load_system(SYSTEMS / "test2.toml", fmu_dir=project_fmus, stop_time_s=STOP_S), tmp_path / "fmu")
    with emulator(project_fmus, "--protocol", str(version)) as (_proc, port):
        cmd = [sys.executable, "-m", "cosim", "run", str(SYSTEMS / "test2_hil.toml"), "--fmu-dir", str(project_fmus),
               "--stop-time", str(STOP_S), "--set", f"plant.port={port}", "--out", str(tmp_path / "hil")]
        done = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    run = json.loads((tmp_path / "hil" / "run.json").read_text())
    # the summary line (the report's line follows it) ends with the link's non-zero counters, protocol, tick
    assert re.search(rf"; link: .*\(protocol {version}, tick_ms 10\)$", done.stdout.splitlines()[0]), \
        done.stdout
    assert run["status"] == "completed" and run["realtime"]["steps"] == round(STOP_S / STEP_S)
    fmu, hil = _columns(ref.csv_path), _columns(tmp_path / "hil" / "trajectory.csv")
    _assert_hard_bounds(fmu)
    _assert_hard_bounds(hil)
    assert set(hil["plant.link_status"][1:]) <= {0, 1} and hil["plant.truth_available"][-1] == 1
    # Not exact: the robot ticks on its own clock, so a command acts one tick later than on the
    # plant FMU (rtt ~ one tick), and overrunning steps leave ticks without a new command.
    first = slice(0, 21)  # the first 0.2 s
    for m in MOTOR_NAMES:
        assert np.max(np.abs(hil[f"plant.theta_{m}"][first] - fmu[f"plant.theta_{m}"][first])) < 0.3
    assert _tracking_error_mm(hil).max() < _tracking_error_mm(fmu).max() + 0.5
    # measurement_delay = 1 plans over that tick: the path keeps the plant FMU's pace (measured
    # xi 0.0240 against 0.0237 at 1.5 s; without it 0.0167, and s-bar 0.35 against 0.49 over 5 s).
    # Loose bounds: a loaded machine misses real-time ticks.
    assert 0.8 < hil["controller.xi"][-1] / fmu["controller.xi"][-1] < 1.25
    assert np.median(hil["plant.rtt"][1:]) < 2.5 * STEP_S * 1e3


@pytest.mark.parametrize("version", [2, 3])
def test_closed_loop_with_a_key_loss_duplicates_reordering_and_delay_completes_within_bounds(project_fmus, tmp_path,
                                                                                          key_file, controller_fmu,
                                                                                          version):
    system = None
    summary = tmp_path / "robot.json"
    with emulator(project_fmus, "--protocol", str(version), "--loss", "0.2", "--duplicate", "0.1", "--reorder", "0.1",
                  "--delay-ms", "20", "--jitter-ms", "2", "--seed", "5", "--key-file", str(key_file),
                  "--summary-json", str(summary)) as (_proc, port):
        system = load_system(SYSTEMS / "test2_hil.toml", fmu_dir=project_fmus, stop_time_s=STOP_S,
                             overrides=[f"plant.port={port}", f"plant.key_file='{key_file}'"],
                             fmus={"controller": f"{controller_fmu}.fmu"})
        result = run_system(system, tmp_path / "out")
    assert result.completed and result.pacing is not None and result.pacing.steps == round(STOP_S / STEP_S)
    c = _columns(result.csv_path)
    _assert_hard_bounds(c)
    stale = c["plant.stale_samples"]
    assert stale[-1] > 0 and np.all(np.diff(stale) >= 0)
    # each stale step flagged: 1, or (v3) 4 while a resume is under way
    assert np.array_equal(np.diff(stale) == 1, np.isin(c["plant.link_status"][1:], (1, 4)))
    assert c["plant.dropped_packets"][-1] > 0  # duplicates and overtaken (late) states
    assert 2 not in c["plant.link_status"]
    assert np.median(c["plant.rtt"][1:]) > 40.0  # two 20 ms legs
    assert c["plant.auth_dropped"][-1] == 0  # network faults are not forgeries
    applied = c["plant.applied_step"][1:]
    assert np.all(np.diff(applied) >= 0) and applied[-1] > 0.8 * STOP_S / STEP_S - 10  # the echo advances
    assert c["plant.applied_point"].max() >= 1  # lost commands: the robot went on along (or past) the plan
    link = json.loads(result.run_json_path.read_text())["link"]  # the adapter's final link_counters
    assert sum(link["dropped"].values()) == c["plant.dropped_packets"][-1] and link["auth_dropped"] == 0
    assert link["stale_samples"] == stale[-1] and link["late_samples"] > 0 and result.link == {"plant": link}
    robot = json.loads(summary.read_text())
    assert robot["auth_dropped"] == 0 and robot["foreign_applied"] == 0 and robot["sessions"] == 1
    assert robot["missed_commands"] > 0 and robot["plan_points_followed"] + robot["braking_ticks"] > 0


def run_killed_mid_run(project_fmus: Path, out: Path, overrides: list[str], *emulator_args: str,
                       rows: int = 60) -> RunFailed:
    """Run test 2 for 5 s against an emulator that is killed once the run's CSV has more than
    ``rows`` lines; the run's failure (``overrides`` get ``plant.port``)."""
    with emulator(project_fmus, *emulator_args) as (proc, port):
        system = load_system(SYSTEMS / "test2_hil.toml", fmu_dir=project_fmus, stop_time_s=5.0,
                             overrides=[f"plant.port={port}", *overrides])
        csv_path = out / "trajectory.csv"

        def kill_after_rows() -> None:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                if csv_path.is_file() and csv_path.read_text().count("\n") > rows:
                    proc.kill()
                    return
                time.sleep(0.01)

        killer = threading.Thread(target=kill_after_rows, daemon=True)
        killer.start()
        with pytest.raises(RunFailed) as err:
            run_system(system, out)
        killer.join(timeout=5)
    return err.value


def test_emulator_killed_mid_run_trips_the_watchdog_and_keeps_every_row(project_fmus, tmp_path):
    watchdog_s = 0.2
    csv_path = tmp_path / "out" / "trajectory.csv"
    # the controller's supervisor would stop the robot first (echo age 11 steps after the link
    # dies); this test is the watchdog's
    failure = run_killed_mid_run(project_fmus, tmp_path / "out",
                                 [f"plant.watchdog_timeout={watchdog_s}", "controller.sup_echo_age=100"])
    cause = failure.__cause__
    assert isinstance(cause, FmiCallError) and cause.component == "plant" and cause.function == "fmi2DoStep"
    # fmi2Error, not fmi2Discard (nothing to retry), the run stopped at the first trip
    assert cause.status == 3 and "returned error" in str(cause)
    assert len([m for m in cause.messages if m.startswith("[ERROR] do_step: robot link watchdog tripped")]) == 1
    # tripped on the link's own clock once the newest state was older than the watchdog (how soon
    # after: test_link.py, on a stepped clock; here a loaded machine may stretch a step)
    ages = [float(m) for msg in cause.messages for m in re.findall(r"no new state for ([0-9.]+) s", msg)]
    assert ages and ages[0] > watchdog_s and "watchdog_timeout 0.2 s" in " ".join(cause.messages)
    c = _columns(csv_path)
    steps = failure.result.steps
    assert len(c["time"]) == steps + 1  # every step up to the fault is logged
    last_fresh = int(np.nonzero(c["plant.link_status"] == 0)[0][-1])
    assert np.all(c["plant.link_status"][last_fresh + 1:] == 1)  # held and flagged until the trip
    doc = json.loads((tmp_path / "out" / "run.json").read_text())
    assert doc["status"].startswith("failed")
    # the counters of the step that tripped (read after it failed): its own stale step included
    assert doc["link"]["stale_samples"] == c["plant.stale_samples"][-1] + 1 and doc["link"]["protocol"] == 2


# --- real-time pacing (the master's Pacer, on a fake clock) -----------------------------------------

def _pace(policy: str, step_costs_s: list[float]):
    from cosim.core.pacing import Pacer

    clock = FakeClock()
    pacer = Pacer(STEP_S, policy, clock=clock, sleep=clock.sleep)
    pacer.start()
    starts = []
    for k, cost in enumerate(step_costs_s):
        pacer.wait(k)
        starts.append(clock.now - 100.0)
        clock.now += cost
        pacer.finished(k)
    return pacer.stats(), starts


def test_pacer_starts_steps_on_absolute_deadlines_and_counts_overruns():
    stats, starts = _pace("warn", [0.004, 0.025, 0.004, 0.004, 0.004])
    assert starts == pytest.approx([0.0, 0.01, 0.035, 0.039, 0.043])  # late: next steps at once, no drift
    assert stats.overruns == 3 and stats.max_lateness_ms == pytest.approx(15.0) and stats.skipped_periods == 0  # 15, 9, 3 ms
    stats, starts = _pace("skip", [0.004, 0.025, 0.004, 0.004])
    assert starts == pytest.approx([0.0, 0.01, 0.04, 0.05])  # deadlines moved back by the 2 periods missed
    assert stats.overruns == 1 and stats.skipped_periods == 2


def test_pacer_abort_policy_raises_and_the_config_checks_its_keys(project_fmus, tmp_path):
    from cosim.core.errors import ConfigError
    from cosim.core.pacing import OverrunError

    with pytest.raises(OverrunError, match=r"real-time step 1 .* ended 5.00 ms after its deadline"):
        _pace("abort", [0.004, 0.015])
    text = (SYSTEMS / "test2_hil.toml").read_text()
    path = tmp_path / "bad.toml"
    path.write_text(text.replace("realtime = true", 'realtime = "yes"').replace(
        'overrun = "skip"', 'overrun = "later"'))
    with pytest.raises(ConfigError) as err:
        load_system(path, fmu_dir=project_fmus)
    assert "experiment.overrun: expected one of ['warn', 'skip', 'abort'], got 'later'" in str(err.value)
    assert "components.plant.realtime: expected true or false, got 'yes'" in str(err.value)
    system = load_system(SYSTEMS / "test2_hil.toml", fmu_dir=project_fmus)
    assert system.realtime and system.experiment.overrun == "skip"  # no catch-up bursts on the robot
    assert not load_system(SYSTEMS / "test2.toml", fmu_dir=project_fmus).realtime


# --- plan streaming and forgery, end to end through the adapter FMU and the emulator --------------

def test_the_adapter_streams_the_plan_and_publishes_the_robot_echo(project_fmus, robot, tmp_path):
    inst = _Instance(project_fmus / "HilAdapter.fmu", tmp_path, {"port": robot, "theta0_W": 20.0})
    assert inst.fmu.getInteger([inst.vr["applied_step"], inst.vr["applied_point"]]) == [-1, 0]
    names = list(plant_spec.THETA_CMD_NAMES) + [n for point in plant_spec.PLAN_THETA_NAMES for n in point]
    w = MOTOR_NAMES.index("W")
    last = len(plant_spec.PLAN_THETA_NAMES)  # the plan's last point: W 20 -> 20 + 0.05 * last rad
    plan = [[20.0 + (0.05 * j if i == w else 0.0) for i in range(5)] for j in range(last + 1)]
    inst.fmu.setReal([inst.vr[n] for n in names], [v for point in plan for v in point])
    inst.fmu.setReal([inst.vr[n] for point in plant_spec.PLAN_THETA_DOT_NAMES for n in point], [0.0] * (5 * last))
    inst.fmu.setReal([inst.vr["brake_decel"]], [100.0])
    inst.fmu.setInteger([inst.vr["cmd_step"]], [40])
    inst.fmu.doStep(currentCommunicationPoint=0.0, communicationStepSize=STEP_S)
    time.sleep(0.3)  # the master stalls: 30 robot ticks without a command (17 along the plan, then braking)
    inst.fmu.setInteger([inst.vr["cmd_step"]], [41])
    inst.fmu.setReal([inst.vr[n] for n in plant_spec.THETA_CMD_NAMES], [float("nan")] * 5)  # held, not sent
    inst.fmu.doStep(currentCommunicationPoint=STEP_S, communicationStepSize=STEP_S)
    applied_step, applied_point = inst.fmu.getInteger([inst.vr["applied_step"], inst.vr["applied_point"]])
    # the newest state may already answer the HOLD, which keeps the echo: still plan 40, far along it
    assert applied_step == 40 and applied_point >= last, (applied_step, applied_point)
    assert inst.real(["theta_W"])[0] == pytest.approx(20.0 + 0.05 * last, abs=0.05)  # to the plan's last point
    inst.fmu.terminate()


@pytest.mark.parametrize("version", [2, 3])
def test_forged_and_replayed_datagrams_from_a_sniffer_are_never_applied_and_all_counted(project_fmus, tmp_path,
                                                                                          key_file, version):
    sniffer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sniffer.bind(("127.0.0.1", 0))
    sniffer.settimeout(0.05)
    summary = tmp_path / "robot.json"
    sent = {"forged": 0}
    stop = threading.Event()

    def attack(target: tuple[str, int]) -> None:
        own: set[bytes] = set()  # the tap copies the attacker's datagrams too: answer only the adapter's
        while not stop.is_set():
            try:
                data = sniffer.recv(4096)
            except socket.timeout:
                continue
            if data in own:
                continue
            forged = data[:-1] + bytes([data[-1] ^ 0x01])  # one bit of the tag
            own.update((data, forged))
            sniffer.sendto(data, target)                   # replayed as seen
            sniffer.sendto(forged, target)
            sent["forged"] += 2

    with emulator(project_fmus, "--protocol", str(version), "--key-file", str(key_file), "--tap-port",
                  str(sniffer.getsockname()[1]),
                  "--summary-json", str(summary)) as (proc, port):
        attacker = threading.Thread(target=attack, args=(("127.0.0.1", port),), daemon=True)
        attacker.start()
        system = load_system(SYSTEMS / "test2_hil.toml", fmu_dir=project_fmus, stop_time_s=1.0,
                             overrides=[f"plant.port={port}", f"plant.key_file='{key_file}'"])
        result = run_system(system, tmp_path / "out")
        time.sleep(0.3)  # the last copies are answered, then the attacker stops
        stop.set()
        attacker.join(timeout=2)
    sniffer.close()
    assert result.completed
    robot = json.loads(summary.read_text())
    assert sent["forged"] > 150  # it saw (and answered) most of the run's datagrams
    assert robot["foreign_applied"] == 0 and robot["sessions"] == 1
    # Every one of them, nothing else, but for the copies of the adapter's HELLO of the version the
    # robot does not speak (protocol 0 sends both): that one, and the attacker's two copies of it,
    # fail the version check before any tag is looked at (bad_version, 3 per HELLO round). A v3
    # robot also answers a replayed HELLO of its session with the same WELCOME (harmless: opening a
    # session needs a COMMAND with the session key) instead of dropping it; the attacker's copies of
    # what it sends back (that WELCOME, RESTART notices for commands of the ended session) are
    # kinds a robot never receives: wrong_direction, counted as auth.
    other_version = robot["dropped"].get("bad_version", 0)
    assert other_version % 3 == 0 and 1 <= other_version // 3 <= 3, robot["dropped"]
    answered = robot["other"].get("welcomes_repeated", 0) if version == 3 else 0
    assert robot["auth_dropped"] + 2 * other_version // 3 + answered == sent["forged"], (robot["dropped"], answered)
    c = _columns(result.csv_path)
    assert c["plant.auth_dropped"][-1] == 0 and set(c["plant.link_status"][1:]) <= {0, 1}
