"""Benchmark of the MPC step on a realistic closed loop: per QP backend, against the full-NLP reference.

The controller core (:class:`fmu_controller.mpc.MpcController`) drives the plant core
(:class:`plant_models.transmission.TendonPlant`) in this process, without FMUs, so the numbers
are the controller's own cost per 10 ms step. The controller is configured as the controller FMU
configures itself (its parameters' start values, :func:`bench_config`) with Table II test 2's
parameters (tau_max 1 mN·m, velocity and acceleration bounds 100, T = 30 s), from the
inverse-kinematics posture of the path's first point, with the trained torque model when it
exists (else ``TorqueModel.random(0)``; the result says which). Every configuration runs the same number of steps from the same start;
the first ``warmup_steps`` are left out of the statistics (allocation, first hot start).

The system-level numbers come from :mod:`cosim.tools.bench_system` in the same run: the 30 s closed
loop of test 2 through the FMUs (wall time, real-time factor, the FMU layer's cost per step), the
peak RSS of a process that runs only the controller, and the torque model's training time.

The machine is shared: the run is short by design, and the printout gives the load average so a
reader can judge the numbers. Aims (issue "Benchmarks"): default-backend median <= 300 µs,
p99 <= 1000 µs, >= 40x faster than the NLP reference, the 30 s FMU closed loop in <= 1 s, a
controller-only peak RSS <= 300 MB; a missed aim is printed with its factor.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from cosim.tools.bench_horizons import check_horizons, format_horizons, time_horizons
from cosim.tools.bench_native import format_native, native_aims
from cosim.tools.bench_system import (BENCH_PARAMETERS, CLOSED_LOOP_S, CLOSED_LOOP_TEST,
                                      fmu_closed_loop, training_time)
from cosim.core.paths import DEFAULT_FMU_DIR

log = logging.getLogger(__name__)

#: Backends measured by default. qrqp is left out: ~0.16 s per step on this QP (measured), it
#: would dominate the run; it can still be named explicitly.
DEFAULT_BACKENDS: tuple[str, ...] = ("qpoases", "proxqp", "daqp", "osqp")
AIM_MEDIAN_US, AIM_P99_US, AIM_SPEEDUP = 300.0, 1000.0, 40.0
AIM_CLOSED_LOOP_WALL_S, AIM_PEAK_RSS_MB = 1.0, 300.0
#: System-level keys (FMU closed loop, memory, training); None in the JSON when not measured.
OTHER_KEYS: tuple[str, ...] = ("closed_loop_wall_s", "real_time_factor", "fmu_overhead_us_per_step",
                               "controller_peak_rss_mb", "train_wall_s")


def _model_path() -> Path:
    import fmu_controller

    return Path(fmu_controller.__file__).with_name("data") / "torque_ann.npz"


def _load_model(model_path: Path | None) -> tuple[Any, str]:
    from fmu_controller.torque_model import TorqueModel

    path = _model_path() if model_path is None else Path(model_path)
    if path.exists():
        return TorqueModel.load(path), f"trained ({path.name})"
    return TorqueModel.random(0), "TorqueModel.random(0) (no trained model file)"


def bench_config(**overrides: Any) -> Any:
    """The MpcConfig of the benchmark, plus ``overrides`` (MpcConfig fields).

    Built as the controller FMU builds its own: from its parameters' start values
    (:func:`fmu_controller.controller_spec.default_parameters`) with :data:`BENCH_PARAMETERS` set,
    so the benchmark measures the controller users run.
    """
    from fmu_controller import controller_spec
    from fmu_controller.mpc_config import MpcConfig

    fields = controller_spec.config_fields({**controller_spec.default_parameters(), **BENCH_PARAMETERS})
    fields.update(overrides)
    return MpcConfig(**fields)


def closed_loop(config: Any, model: Any, steps: int) -> dict[str, Any]:
    """Run ``steps`` controller+plant steps; per-step controller times (s) and loop facts."""
    from fmu_controller.mpc import MpcController
    from fmu_controller.mpc_result import MpcStatus
    from plant_models import kinematics as K
    from plant_models.transmission import TendonPlant

    ctl = MpcController(config, model)
    plant = TendonPlant(theta0=K.inverse_kinematics(config.path.point(0.0)))
    theta, theta_dot = plant.theta.copy(), plant.theta_dot.copy()
    times = np.empty(steps)
    statuses = np.zeros(len(MpcStatus), dtype=int)
    t0 = time.perf_counter()
    for k in range(steps):
        r = ctl.step(theta, theta_dot)
        times[k] = r.timings.total_s
        statuses[int(r.status)] += 1
        out = plant.step(r.command.theta_rad, r.command.theta_dot_rad_s)
        theta, theta_dot = out.theta, out.theta_dot
    wall = time.perf_counter() - t0
    fast = getattr(ctl.backend, "stats", None)
    return {"times_s": times, "wall_s": wall, "xi": ctl.xi, "statuses": {s.name: int(statuses[s]) for s in MpcStatus
                                                                         if statuses[s]},
            "qp_stats": dict(fast) if isinstance(fast, dict) else None}  # the backend's own counters


def _stats_us(times_s: np.ndarray) -> dict[str, float]:
    us = 1e6 * np.asarray(times_s)
    return {"median": float(np.median(us)), "p90": float(np.percentile(us, 90)),
            "p99": float(np.percentile(us, 99)), "max": float(np.max(us))}


def machine_info() -> dict[str, Any]:
    """CPU model, logical cores and the load average at the time of the run."""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    return {"cpu_model": model, "cores": os.cpu_count(), "load_average": load, "python": platform.python_version()}


def controller_peak_rss_mb(steps: int = 20) -> float | None:
    """Peak resident memory (MB) of a child process that builds the controller and runs ``steps`` steps."""
    code = ("import resource, sys; from cosim.tools.bench import _rss_probe; _rss_probe(int(sys.argv[1])); "
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)")
    try:
        done = subprocess.run([sys.executable, "-c", code, str(steps)], capture_output=True, text=True, timeout=300,
                              check=True)
        return float(done.stdout.strip().splitlines()[-1]) / 1024.0  # ru_maxrss is in KiB on Linux
    except (subprocess.SubprocessError, OSError, ValueError, IndexError) as exc:
        log.warning("peak-RSS probe failed: %s", exc)
        return None


def _rss_probe(steps: int) -> None:
    """Child side of :func:`controller_peak_rss_mb`: the controller alone, with the bench's settings."""
    model, _ = _load_model(None)
    closed_loop(bench_config(), model, steps)


def run_bench(out_path: str | Path, *, steps: int = 300, nlp_steps: int = 100, warmup_steps: int = 10,
              backends: Sequence[str] = DEFAULT_BACKENDS, measure_rss: bool = True,
              model_path: str | Path | None = None, fmu_dir: str | Path | None = None,
              closed_loop_s: float | None = None, train_data: str | Path | None = None,
              horizons: Sequence[int] = (), native_fmu_dir: str | Path | None = None,
              echo: Callable[[str], None] = print) -> dict[str, Any]:
    """Measure the MPC step per backend and the NLP reference, and the system-level numbers; write
    JSON to ``out_path``; return it.

    ``steps`` per RTI configuration (``nlp_steps`` for ipopt), of which the first ``warmup_steps``
    are not counted. ``fmu_dir``: run the ``closed_loop_s`` FMU closed loop with the FMUs there
    (built there first if missing); None: not run. ``train_data``: time the training on that data
    set (collected first if missing); None: not run. ``horizons``: also time the default backend at
    these horizons N (5..40, :mod:`cosim.tools.bench_horizons`). ``native_fmu_dir``: the native FMU
    there too (:mod:`cosim.tools.bench_native`). ``echo`` receives progress and the table.
    JSON keys: default_backend, model, settings, mpc_step_us {row: {median, p90, p99, max}},
    nlp_reference_step_us {median, p99}, speedup_vs_nlp, aims, machine, loops (per row: wall
    time, final xi, statuses, active-set counts), in_process_loop_wall_s, fmu_closed_loop,
    training, mpc_step_us_by_horizon {"N": {...}} (None without ``horizons``), OTHER_KEYS (None where
    not measured), native rows ``native``/``native_do_step_fmpy`` and ``native_closed_loop``.
    Raises ValueError for step counts that leave nothing to measure, or a horizon out of range.
    """
    _check_counts(steps=steps, nlp_steps=nlp_steps, warmup_steps=warmup_steps, backends=backends)
    horizons = check_horizons(horizons)
    model, model_name = _load_model(model_path)
    base = bench_config()
    default_backend = base.backend
    step_us, nlp_stats, loops = _time_steps(model, backends, steps=steps, nlp_steps=nlp_steps,
                                            warmup_steps=warmup_steps, echo=echo)
    by_horizon = (time_horizons(model, horizons, steps=steps, warmup_steps=warmup_steps,
                                config_of=lambda n: bench_config(horizon=n), stats_of=_stats_us, echo=echo)
                  if horizons else None)
    ref_row = default_backend if default_backend in step_us else next(iter(step_us))
    speedup = nlp_stats["median"] / step_us[ref_row]["median"]
    default_loop = loops[ref_row]
    result: dict[str, Any] = {key: None for key in OTHER_KEYS}
    result.update({
        "default_backend": default_backend,
        "model": model_name,
        "settings": _settings(base, steps=steps, nlp_steps=nlp_steps, warmup_steps=warmup_steps),
        "mpc_step_us": step_us,
        "mpc_step_us_by_horizon": by_horizon,
        "nlp_reference_step_us": {"median": nlp_stats["median"], "p99": nlp_stats["p99"]},
        "speedup_vs_nlp": speedup,
        "machine": machine_info(),
        "loops": loops,
        # Controller + plant cores in this process, no FMU layer, `steps` steps.
        "in_process_loop_wall_s": default_loop["wall_s"],
    })
    if measure_rss:
        result["controller_peak_rss_mb"] = controller_peak_rss_mb()
    _add_system_numbers(result, fmu_dir=fmu_dir, closed_loop_s=closed_loop_s, train_data=train_data, echo=echo)
    _add_native(result, native_fmu_dir, closed_loop_s or CLOSED_LOOP_S, warmup_steps, echo)
    result["aims"] = _aims(step_us[ref_row], speedup, result) | native_aims(result)
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2, default=float) + "\n")
    for line in format_table(result):
        echo(line)
    return result


def _settings(base: Any, **counts: int) -> dict[str, Any]:
    """The measured configuration's bounds and path period, and the step counts, for the JSON."""
    return {"tau_max_mnm": base.tau_max_mnm[0], "theta_dot_max_rad_s": base.theta_dot_max_rad_s[0],
            "theta_ddot_max_rad_s2": base.theta_ddot_max_rad_s2[0], "path_period_s": base.path_period_s,
            "velocity_anchor": base.velocity_anchor, **counts}


def _check_counts(*, steps: int, nlp_steps: int, warmup_steps: int, backends: Sequence[str]) -> None:
    """Raise ValueError for step counts that leave nothing to measure or an unknown backend."""
    from fmu_controller.mpc_config import QP_BACKENDS

    if steps <= warmup_steps or nlp_steps <= warmup_steps or warmup_steps < 0:
        raise ValueError(f"steps, nlp_steps: expected > warmup_steps = {warmup_steps}, got {steps}, {nlp_steps}")
    unknown = [b for b in backends if b not in QP_BACKENDS]
    if unknown:
        raise ValueError(f"backends: expected names from {list(QP_BACKENDS)}, got {unknown}")


def _time_steps(model: Any, backends: Sequence[str], *, steps: int, nlp_steps: int, warmup_steps: int,
                echo: Callable[[str], None]
                ) -> tuple[dict[str, dict[str, float]], dict[str, float], dict[str, Any]]:
    """The in-process closed loops: step-time statistics (us) per backend and of the NLP reference,
    and each loop's record without its times (keys: the backends, ``nlp``)."""
    rows: list[tuple[str, dict[str, Any]]] = [(b, {"backend": b}) for b in backends]
    step_us: dict[str, dict[str, float]] = {}
    loops: dict[str, Any] = {}
    echo(f"timing the MPC step: {len(rows)} configurations x {steps} steps, the NLP reference x {nlp_steps} ...")
    for name, overrides in rows:
        loop = closed_loop(bench_config(**overrides), model, steps)
        step_us[name] = _stats_us(loop["times_s"][warmup_steps:])
        loops[name] = {k: v for k, v in loop.items() if k != "times_s"}
    nlp = closed_loop(bench_config(solver_mode="nlp"), model, nlp_steps)
    nlp_stats = _stats_us(nlp["times_s"][warmup_steps:])
    loops["nlp"] = {k: v for k, v in nlp.items() if k != "times_s"}
    return step_us, nlp_stats, loops


def _add_system_numbers(result: dict[str, Any], *, fmu_dir: str | Path | None, closed_loop_s: float | None,
                        train_data: str | Path | None, echo: Callable[[str], None]) -> None:
    """Into ``result``: the FMU closed loop (if ``fmu_dir``) and the training time (if ``train_data``)."""
    if fmu_dir is not None:
        result["fmu_closed_loop"] = _fmu_loop(Path(fmu_dir), closed_loop_s or CLOSED_LOOP_S, echo)
        result["closed_loop_wall_s"] = result["fmu_closed_loop"]["wall_s"]
        result["real_time_factor"] = result["fmu_closed_loop"]["real_time_factor"]
        result["fmu_overhead_us_per_step"] = result["fmu_closed_loop"]["fmu_overhead_us_per_step"]
    if train_data is not None:
        plant_fmu = Path(fmu_dir or DEFAULT_FMU_DIR) / "MicroIgesPlant.fmu"
        result["training"] = training_time(Path(train_data), plant_fmu=plant_fmu, echo=echo)
        result["train_wall_s"] = result["training"]["train_wall_s"]


def _add_native(result: dict[str, Any], fmu_dir: str | Path | None, stop_time_s: float, warmup_steps: int,
                echo: Callable[[str], None]) -> None:
    """Into ``result``: the native controller's rows and closed loop (``fmu_dir`` None: not run), or
    why they were not measured."""
    from cosim.tools.bench_native import NATIVE_FMU, bench_native

    if fmu_dir is None:
        return
    fmu_dir = Path(fmu_dir)
    reason = _native_fmus_ready(fmu_dir, echo)
    if reason is not None:
        echo(f"native controller: not measured, {reason}")
        result["native"] = {"reason": reason}
        return
    native = bench_native(fmu_dir, stop_time_s=stop_time_s, warmup_steps=warmup_steps, stats_of=_stats_us,
                          echo=echo)
    result["mpc_step_us"]["native"] = native["c_host_step_us"]
    result["mpc_step_us"]["native_do_step_fmpy"] = native["fmpy_do_step_us"]
    result["mpc_step_us"]["python_fmu_do_step_fmpy"] = native["python_fmu_do_step_us"]
    result["mpc_step_us"]["core_api"] = native["core_api_step_us"]
    result["native_closed_loop"] = native["closed_loop"]
    result["native"] = {"fmu": NATIVE_FMU, "replay_max_diff_rad": native["replay_max_diff_rad"]}


def _native_fmus_ready(fmu_dir: Path, echo: Callable[[str], None]) -> str | None:
    """Build what the native closed loop needs in ``fmu_dir`` if missing; None, or why it cannot run."""
    from cosim.packaging.fmu_build import build_all, outdated
    from cosim.packaging.native_fmu import NativeBuildError, build_native_fmu, native_outdated

    stale = outdated(fmu_dir)
    if stale:
        echo(f"building the FMUs into {fmu_dir} (missing or out of date: {', '.join(stale)}) ...")
        build_all(fmu_dir)
    if native_outdated(fmu_dir):
        echo(f"building the native controller FMU into {fmu_dir} ...")
        try:
            build_native_fmu(fmu_dir)
        except NativeBuildError as exc:
            return str(exc)
    return None


def _fmu_loop(fmu_dir: Path, stop_time_s: float, echo: Callable[[str], None]) -> dict[str, Any]:
    """The FMU closed loop of :mod:`cosim.tools.bench_system`, (re)building the FMUs first if they are
    missing or older than this tree's code."""
    from cosim.packaging.fmu_build import build_all, outdated

    stale = outdated(fmu_dir)
    if stale:
        echo(f"building the FMUs into {fmu_dir} (missing or out of date: {', '.join(stale)}) ...")
        build_all(fmu_dir)
    echo(f"closed loop: systems/test{CLOSED_LOOP_TEST}.toml through the FMUs, {stop_time_s:g} s simulated ...")
    return fmu_closed_loop(fmu_dir, stop_time_s)


def _aims(default: dict[str, float], speedup: float, result: dict[str, Any]) -> dict[str, Any]:
    """Every aim with its measured value (None: not measured in this run) and whether it is met."""
    def aim(target: float, value: float | None, at_most: bool = True) -> dict[str, Any]:
        met = None if value is None else (value <= target if at_most else value >= target)
        return {"aim": target, "value": value, "met": met}

    return {"median_us": aim(AIM_MEDIAN_US, default["median"]),
            "p99_us": aim(AIM_P99_US, default["p99"]),
            "speedup_vs_nlp": aim(AIM_SPEEDUP, speedup, at_most=False),
            "closed_loop_wall_s": aim(AIM_CLOSED_LOOP_WALL_S, result.get("closed_loop_wall_s")),
            "controller_peak_rss_mb": aim(AIM_PEAK_RSS_MB, result.get("controller_peak_rss_mb"))}


_AIM_UNITS = {"median_us": "µs", "p99_us": "µs", "closed_loop_wall_s": "s", "controller_peak_rss_mb": "MB",
              "native_median_us": "µs", "native_p99_us": "µs", "native_do_step_median_us": "µs",
              "python_fmu_do_step_median_us": "µs", "core_api_step_median_us": "µs",
              "native_controller_share_percent": "%"}


def format_table(result: dict[str, Any]) -> list[str]:
    """The human-readable summary of a :func:`run_bench` result."""
    m = result["machine"]
    lines = [f"MPC step benchmark: model {result['model']}; machine {m['cpu_model']}, {m['cores']} cores, "
             f"load {m['load_average']}",
             f"{'configuration':24s} {'median':>9s} {'p90':>9s} {'p99':>9s} {'max':>9s}   (µs per step)"]
    for name, s in result["mpc_step_us"].items():
        if name.startswith(("native", "python_fmu", "core_api")):
            continue  # the core's rows: printed with the native closed loop below
        tag = "  (default)" if name == result["default_backend"] else ""
        lines.append(f"{name:24s} {s['median']:9.0f} {s['p90']:9.0f} {s['p99']:9.0f} {s['max']:9.0f}{tag}")
    n = result["nlp_reference_step_us"]
    lines.append(f"{'nlp (ipopt) reference':24s} {n['median']:9.0f} {'':>9s} {n['p99']:9.0f}")
    lines.append(f"speedup of the default backend over the NLP reference (medians): {result['speedup_vs_nlp']:.1f}x")
    lines.extend(format_horizons(result.get("mpc_step_us_by_horizon") or {}))
    if result.get("controller_peak_rss_mb") is not None:
        lines.append(f"controller-only peak RSS: {result['controller_peak_rss_mb']:.0f} MB")
    loop = result.get("fmu_closed_loop")
    if loop is not None:
        lines.append(f"closed loop through the FMUs, test {CLOSED_LOOP_TEST}, {loop['simulated_s']:g} s simulated: "
                     f"{loop['wall_s']:.2f} s wall stepping ({loop['wall_with_setup_s']:.2f} s with set-up), "
                     f"real-time factor {loop['real_time_factor']:.3f}")
        per = 1e6 / loop["steps"]
        lines.append(f"  per step: controller solve {loop['controller_solve_s'] * per:.0f} µs, plant physics "
                     f"{loop['plant_core_s'] * per:.0f} µs, FMU layer and master {loop['fmu_overhead_us_per_step']:.0f} µs")
    if result.get("native_closed_loop") is not None:
        lines.extend(format_native({"closed_loop": result["native_closed_loop"],
                                    "c_host_step_us": result["mpc_step_us"]["native"],
                                    "fmpy_do_step_us": result["mpc_step_us"]["native_do_step_fmpy"],
                                    "python_fmu_do_step_us": result["mpc_step_us"]["python_fmu_do_step_fmpy"],
                                    "core_api_step_us": result["mpc_step_us"]["core_api"],
                                    "replay_max_diff_rad": result["native"]["replay_max_diff_rad"]}))
    elif result.get("native") is not None:
        lines.append(f"native controller: not measured, {result['native']['reason']}")
    training = result.get("training")
    if training is not None:
        if training["train_wall_s"] is None:
            lines.append(f"training: not measured, {training['reason']}")
        else:
            collected = (f" (data set collected first in {training['collect_wall_s']:.0f} s)"
                         if training["collect_wall_s"] is not None else "")
            lines.append(f"training the torque model: {training['train_wall_s']:.1f} s, {training['epochs']} epochs"
                         f"{collected}")
    for key, a in result["aims"].items():
        unit = _AIM_UNITS.get(key, "x")
        if a["met"] is None:
            lines.append(f"aim {key}: not measured in this run")
        elif a["met"]:
            lines.append(f"aim {key}: met ({a['value']:.1f} {unit} vs {a['aim']:g} {unit})")
        elif key == "speedup_vs_nlp":
            lines.append(f"aim {key}: MISSED, {a['value']:.1f}x vs >= {a['aim']:.0f}x "
                         f"(short by a factor {a['aim'] / a['value']:.1f})")
        else:
            lines.append(f"aim {key}: MISSED, {a['value']:.3g} {unit} vs <= {a['aim']:g} {unit} "
                         f"({a['value'] / a['aim']:.1f}x over)")
    return lines
