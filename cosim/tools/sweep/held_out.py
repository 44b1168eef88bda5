"""The held-out check of a weight set: paths the tuning never saw, with the paper's weights and with it.

:func:`run_held_out` writes one system file per seeded held-out path
(:mod:`~cosim.tools.sweep.held_out_paths`) into ``OUT/systems/`` (test 1's bounds: τ 1 mN·m,
θ̇ and θ̈ 10, as the two scenarios beyond the paper), adds those scenarios
(``systems/ellipse_offcentre.toml``, ``systems/suture_zigzag.toml``), and runs every system with
every weight set as sweep tasks (:func:`cosim.tools.sweep.tasks.tasks_for` on Dask: self-contained,
resumable by key). Every weight set is complete (the paper's weights with the given ones
replacing theirs), so a system's own ``w_t`` never leaks into the "paper" runs. The table and its
verdict are :mod:`~cosim.tools.sweep.held_out_report`.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from cosim.core.paths import DEFAULT_FMU_DIR, REPO_ROOT
from cosim.core.system import ParamValue
from cosim.tools.sweep.cluster import TaskRunner, dask_client, run_tasks
from cosim.tools.sweep.errors import SweepConfigError
from cosim.tools.sweep.held_out_paths import HeldOutPath, held_out_paths
from cosim.tools.sweep.tasks import FileStore, TaskResult, tasks_for
from cosim.tools.sweep.tuning import PAPER_WEIGHTS

#: The two scenarios beyond the paper that the issue names.
SCENARIOS: tuple[Path, ...] = (REPO_ROOT / "systems" / "ellipse_offcentre.toml",
                               REPO_ROOT / "systems" / "suture_zigzag.toml")
#: The label of the paper's weights, always run first.
PAPER_LABEL = "paper"
#: A held-out run that never ends is killed after this long (s of wall time).
TIMEOUT_S = 1200.0


@dataclass(frozen=True)
class WeightSet:
    """A labelled, complete set of the controller's weights (``controller.w_*`` -> value)."""

    label: str
    parameters: Mapping[str, float]


def parse_weights(text: str) -> WeightSet:
    """``[LABEL:]w_p=1.57e8,w_s=140,...`` or a weight preset's name (``tuned``) -> a WeightSet (the
    paper's weights, these replacing theirs; LABEL defaults to the pairs as written, a preset is
    labelled with its name). SweepConfigError names ``--weights``."""
    if "=" not in text and ":" not in text:
        return _preset_weights(text)
    label, sep, pairs = text.partition(":")
    if not sep:
        label, pairs = text, text
    label = label.strip()
    if not label or label == PAPER_LABEL or any(c in label for c in ",|"):
        raise SweepConfigError(f"--weights {text!r}: expected a label without ',' or '|' and other than "
                               f"{PAPER_LABEL!r} before ':', got {label!r}")
    names = sorted(k.removeprefix("controller.") for k in PAPER_WEIGHTS)
    given: dict[str, float] = {}
    for pair in pairs.split(","):
        name, eq, value = (s.strip() for s in pair.partition("="))
        if name not in names or not eq:
            raise SweepConfigError(f"--weights {text!r}: expected NAME=VALUE pairs with NAME one of {names}, "
                                   f"got {pair.strip()!r}")
        try:
            number = float(value)
        except ValueError:
            number = math.nan
        if not (math.isfinite(number) and number >= 0.0):
            raise SweepConfigError(f"--weights {text!r}: {name}: expected a finite number >= 0, got {value!r}")
        given[f"controller.{name}"] = number
    return WeightSet(label=label, parameters={**PAPER_WEIGHTS, **given})


def _preset_weights(name: str) -> WeightSet:
    from fmu_controller.errors import MpcConfigError
    from fmu_controller.weight_presets import preset

    if name.strip() == PAPER_LABEL:
        raise SweepConfigError(f"--weights {name!r}: the paper's weights always run; expected another preset "
                               "or NAME=VALUE pairs")
    try:
        weights = preset(name.strip())
    except MpcConfigError as exc:
        raise SweepConfigError(f"--weights {name!r}: expected NAME=VALUE pairs or a weight preset: {exc}") from None
    return WeightSet(label=name.strip(), parameters={**PAPER_WEIGHTS,
                                                     **{f"controller.{k}": v for k, v in weights.items()}})


def parse_number(text: str, name: str, *, whole: bool = False, low: float = 0.0, what: str = "") -> float:
    """A command-line number >= ``low`` (a whole one if ``whole``); SweepConfigError naming ``name``,
    the text and ``what`` was expected."""
    what = what or (f"a whole number >= {low:g}" if whole else f"a number >= {low:g}")
    try:
        value = int(text) if whole else float(text)
    except (TypeError, ValueError):
        raise SweepConfigError(f"{name}: expected {what}, got {text!r}") from None
    if not (math.isfinite(value) and value >= low):
        raise SweepConfigError(f"{name}: expected {what}, got {text!r}")
    return value


def paper_weights() -> WeightSet:
    return WeightSet(label=PAPER_LABEL, parameters=dict(PAPER_WEIGHTS))


def system_text(path: HeldOutPath) -> str:
    """The system file of one held-out path (test 1's bounds; the plant starts on the path)."""
    params = {"T": path.parameters["T"], "s_ref": 1.0, "tau_max": 1.0, "theta_dot_max": 10.0,
              "theta_ddot_max": 10.0, **{k: v for k, v in path.parameters.items() if k != "T"}}
    lines = [f"# Held-out path {path.name}: {path.description}.",
             "# Drawn by cosim/tools/sweep/held_out_paths.py; at Table II test 1's bounds, no theta0_*.",
             'connections = [["plant.*", "controller.*"], ["controller.*", "plant.*"]]', "",
             "[experiment]", f"stop_time_s = {4.0 * float(path.parameters['T'])!r}",
             'order = ["controller", "plant"]', 'stop_when = "controller.xi >= 1"', "",
             "[components.controller]", 'fmu = "TendonMpc.fmu"', "", "[components.controller.parameters]"]
    lines += [f"{k} = {v!r}" if not isinstance(v, str) else f'{k} = "{v}"' for k, v in params.items()]
    lines += ["", "[components.plant]", 'fmu = "MicroIgesPlant.fmu"', "", "[report]", 'kind = "tracking"',
              f'title = "{path.name}"', ""]
    return "\n".join(lines)


def write_systems(paths: Sequence[HeldOutPath], folder: Path) -> list[Path]:
    """One system file (and waypoint CSV) per path in ``folder``; their paths."""
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for p in paths:
        p.write_files(folder)
        system = folder / f"{p.name}.toml"
        system.write_text(system_text(p))
        out.append(system)
    return out


@dataclass(frozen=True, kw_only=True)
class HeldOutRun:
    """What :func:`run_held_out` ran: the paths drawn, the systems, the weight sets, one result per
    (weight set, system) in that order, and where the task folders are."""

    paths: tuple[HeldOutPath, ...]
    systems: tuple[Path, ...]
    weights: tuple[WeightSet, ...]
    results: tuple[TaskResult, ...]
    out_dir: Path
    seed: int
    stop_time_s: float | None


def run_held_out(weights: Sequence[WeightSet], *, paths: int, seed: int, out_dir: Path,
                 fmu_dir: Path = DEFAULT_FMU_DIR, stop_time_s: float | None = None, scenarios: bool = True,
                 client: Any = None, scheduler: str | None = None, workers: int = 2,
                 on_done: Callable[[TaskResult], None] | None = None) -> HeldOutRun:
    """Every system (the scenarios, then ``paths`` seeded held-out paths) with the paper's weights and
    each of ``weights``; see the module docstring."""
    if stop_time_s is not None and not (math.isfinite(stop_time_s) and stop_time_s > 0):
        raise SweepConfigError(f"--stop-time: expected a positive number of seconds, got {stop_time_s!r}")
    sets = (paper_weights(), *weights)
    labels = [w.label for w in sets]
    if len(set(labels)) != len(labels):
        raise SweepConfigError(f"--weights: expected distinct labels, got {labels}")
    drawn = held_out_paths(paths, seed)
    out_dir = Path(out_dir)
    systems = (*(SCENARIOS if scenarios else ()), *write_systems(drawn, out_dir / "systems"))
    if not systems:
        raise SweepConfigError("--paths: expected at least one path (0 held-out paths and no scenarios)")
    with contextlib.ExitStack() as stack:
        if client is None:
            client = stack.enter_context(dask_client(scheduler, workers=workers))
        runner = TaskRunner(client, out_dir, FileStore())
        specs = tasks_for(systems, [dict(w.parameters) for w in sets], fmu_dir, runner.store,
                          stop_time_s=stop_time_s, timeout_s=TIMEOUT_S, keep_trajectory=False)
        results = run_tasks(specs, runner, on_done=on_done)
    by_key = {(r.system, _frozen(r.parameters)): r for r in results}
    ordered = [by_key[(Path(s), _frozen(w.parameters))] for w in sets for s in systems]
    return HeldOutRun(paths=tuple(drawn), systems=tuple(Path(s) for s in systems), weights=tuple(sets),
                      results=tuple(ordered), out_dir=out_dir, seed=seed, stop_time_s=stop_time_s)


def _frozen(parameters: Mapping[str, ParamValue]) -> tuple:
    return tuple(sorted((k, repr(v)) for k, v in parameters.items()))
