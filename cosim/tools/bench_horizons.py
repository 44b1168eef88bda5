"""The MPC step per prediction horizon N: how the cost per step grows with N (``bench --horizons``).

Each horizon's controller (the benchmark's configuration with ``horizon = N``) drives its own
plant from the same start; the steps of all horizons are interleaved (step k of every horizon,
then step k + 1), so a change of the machine's load during the run weighs on every horizon
alike and the ratios between them stay meaningful on a shared machine. A horizon's compiled
functions are looked up (or compiled, with a message) when its controller is built, before
any step is timed.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any, Callable, Sequence

if TYPE_CHECKING:
    import numpy as np

#: The horizons the benchmark accepts (and the controller is documented for).
HORIZON_MIN, HORIZON_MAX = 5, 40


def parse_horizons(text: str, *, name: str = "--horizons") -> tuple[int, ...]:
    """``"10,20,30"`` -> (10, 20, 30). Raises ValueError naming ``name``, the value and the range
    for anything but comma-separated integers in HORIZON_MIN..HORIZON_MAX (duplicates dropped)."""
    expected = f"{name}: expected comma-separated horizons N in {HORIZON_MIN}..{HORIZON_MAX}, got {text!r}"
    items = [item.strip() for item in str(text).split(",")]
    bad = [item for item in items if not (item.isdigit() and HORIZON_MIN <= int(item) <= HORIZON_MAX)]
    if not items or bad:
        raise ValueError(f"{expected} ({', '.join(repr(b) for b in bad) or 'nothing'} not in the range)")
    return tuple(dict.fromkeys(int(item) for item in items))


def check_horizons(horizons: Sequence[int]) -> tuple[int, ...]:
    """``horizons`` as a tuple; ValueError naming the parameter for a value outside the range."""
    bad = [h for h in horizons if isinstance(h, bool) or not isinstance(h, int)
           or not HORIZON_MIN <= h <= HORIZON_MAX]
    if bad:
        raise ValueError(f"horizons: expected integers in {HORIZON_MIN}..{HORIZON_MAX}, got {list(horizons)!r}")
    return tuple(dict.fromkeys(horizons))


def interleaved_step_times(configs: Sequence[Any], model: Any, steps: int) -> list[np.ndarray]:
    """Per config, the controller's time per step (s) over ``steps`` closed-loop steps, the
    configs' steps interleaved (module docstring); every loop starts at rest on the path."""
    import numpy as np

    from fmu_controller.mpc import MpcController
    from plant_models import kinematics as K
    from plant_models.transmission import TendonPlant

    loops = []
    for config in configs:
        theta0 = K.inverse_kinematics(config.path.point(0.0))
        plant = TendonPlant(theta0=theta0)
        loops.append([MpcController(config, model), plant, plant.theta.copy(), plant.theta_dot.copy()])
    times = [np.empty(steps) for _ in configs]
    for k in range(steps):
        for loop, t in zip(loops, times):
            ctl, plant, theta, theta_dot = loop
            r = ctl.step(theta, theta_dot)
            t[k] = r.timings.total_s
            out = plant.step(r.command.theta_rad, r.command.theta_dot_rad_s)
            loop[2], loop[3] = out.theta, out.theta_dot
    return times


def time_horizons(model: Any, horizons: Sequence[int], *, steps: int, warmup_steps: int,
                  config_of: Callable[[int], Any], stats_of: Callable[[np.ndarray], dict[str, float]],
                  echo: Callable[[str], None]) -> dict[str, dict[str, float]]:
    """{"N": step-time statistics (µs)} for each horizon, the first ``warmup_steps`` left out.
    ``config_of(N)``: the controller configuration of horizon N."""
    horizons = check_horizons(horizons)
    echo(f"timing the MPC step per horizon: N = {', '.join(map(str, horizons))}, {steps} steps each, interleaved ...")
    t0 = time.perf_counter()
    times = interleaved_step_times([config_of(n) for n in horizons], model, steps)
    echo(f"  ({time.perf_counter() - t0:.1f} s, controllers' set-up included)")
    return {str(n): stats_of(t[warmup_steps:]) for n, t in zip(horizons, times)}


def format_horizons(by_horizon: dict[str, dict[str, float]]) -> list[str]:
    """The per-horizon lines of the benchmark's printout, each median also as a multiple of the
    N = 10 median (of the smallest horizon's when 10 was not measured)."""
    if not by_horizon:
        return []
    base_key = "10" if "10" in by_horizon else min(by_horizon, key=int)
    base = by_horizon[base_key]["median"]
    lines = [f"{'horizon':24s} {'median':>9s} {'p99':>9s} {'max':>9s}   (µs per step; median / N = {base_key}'s)"]
    for n, s in by_horizon.items():
        lines.append(f"{'N = ' + n:24s} {s['median']:9.0f} {s['p99']:9.0f} {s['max']:9.0f}   "
                     f"x{s['median'] / base:.2f}")
    return lines
