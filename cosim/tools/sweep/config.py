"""The sweep file: its records (:class:`SweepConfig` and the ``[random]`` and ``[tune]`` tables)
and :func:`load_sweep`, which reads and checks it.

A sweep file (TOML; every other key is an error naming the file and the key)::

    name = "small"                     # optional; default: the file's stem
    system = "../systems/test2.toml"   # the base system, relative to this file ...
    # systems = ["../systems/test1.toml", "../systems/test6.toml"]   # ... or several scenarios
    stop_time_s = 3.0                  # optional: replaces experiment.stop_time_s of every run
    timeout_s = 600.0                  # optional: a run taking longer is killed and reported failed

    [grid]                             # the Cartesian product of the lists ...
    "controller.w_t" = [10.0, 100.0]
    "plant.friction_scale" = [0.5, 1.5]

    [random]                           # ... or `count` seeded draws from ranges ...
    count = 8
    seed = 1
    "controller.w_t" = { low = 1.0, high = 1000.0, log = true }

    [tune]                             # ... or a search for the weights (see below)
    trials = 40                        # evaluations: one trial runs every system once
    parallel = 2                       # optional: trials in flight at once (2)
    seed = 0
    startup_trials = 8                 # optional: random trials before the model-based sampler (8)
    time_factor = 1.05                 # optional: T_act may be this times its target (1.05)
    start_presets = ["tuned"]          # optional: weight presets tried right after the paper's ([])
    "controller.w_t" = { low = 1.0, high = 1000.0, log = true }

Exactly one of ``[grid]``, ``[random]`` and ``[tune]`` (the search: :mod:`cosim.tools.sweep.tuning`).
Parameters are ``COMPONENT.PARAMETER`` (quoted, or as TOML dotted keys) and are checked against
each system's FMUs by :func:`cosim.core.system.load_system` (unknown names, wrong types: every
value of a grid, the bounds of a range), before any task runs.
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from cosim.core.errors import ConfigError
from cosim.core.toml_file import read_toml
from cosim.core.paths import DEFAULT_FMU_DIR
from cosim.core.system import ParamValue
from cosim.tools.sweep.errors import SweepConfigError

_TOP_KEYS = ("name", "system", "systems", "stop_time_s", "timeout_s", "grid", "random", "tune")
_RANDOM_KEYS = ("count", "seed")
_TUNE_KEYS = ("trials", "parallel", "seed", "startup_trials", "time_factor", "start_presets")
_RANGE_KEYS = ("low", "high", "log")


@dataclass(frozen=True, kw_only=True)
class ParamRange:
    """A range to draw a parameter from: uniform in [low, high], or log-uniform when ``log``."""

    low: float
    high: float
    log: bool = False

    def __post_init__(self) -> None:
        for name in ("low", "high"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise SweepConfigError(f"{name}: expected a finite number, got {v!r}")
        if not self.low < self.high:
            raise SweepConfigError(f"low, high: expected low < high, got {self.low!r}, {self.high!r}")
        if not isinstance(self.log, bool):
            raise SweepConfigError(f"log: expected true or false, got {self.log!r}")
        if self.log and self.low <= 0:
            raise SweepConfigError(f"low: expected > 0 for a log range, got {self.low!r}")

    def draw(self, rng: np.random.Generator) -> float:
        return self.from_unit(float(rng.uniform(0.0, 1.0)))

    def to_unit(self, value: float) -> float:
        """``value`` as a position in [0, 1] of the (log) range."""
        if self.log:
            return (math.log(value) - math.log(self.low)) / (math.log(self.high) - math.log(self.low))
        return (value - self.low) / (self.high - self.low)

    def from_unit(self, u: float) -> float:
        u = min(max(u, 0.0), 1.0)
        if self.log:
            value = math.exp(math.log(self.low) + u * (math.log(self.high) - math.log(self.low)))
        else:
            value = self.low + u * (self.high - self.low)
        return float(min(max(value, self.low), self.high))  # exp(log(x)) may round past a bound


def positive_int(value: Any, where: str) -> int:
    """``value`` if it is an integer >= 1; else a :class:`SweepConfigError` naming ``where``."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise SweepConfigError(f"{where}: expected a positive integer, got {value!r}")
    return value


def _seed(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise SweepConfigError(f"{where}: expected a non-negative integer seed, got {value!r}")
    return value


@dataclass(frozen=True, kw_only=True)
class RandomSpec:
    """``count`` parameter sets drawn from ``ranges`` with ``numpy.random.default_rng(seed)``."""

    count: int
    seed: int
    ranges: Mapping[str, ParamRange]

    def __post_init__(self) -> None:
        positive_int(self.count, "random.count")
        _seed(self.seed, "random.seed")
        if not self.ranges:
            raise SweepConfigError("random: expected at least one 'COMPONENT.PARAMETER' = { low, high } range")

    def parameter_sets(self) -> list[dict[str, ParamValue]]:
        rng = np.random.default_rng(self.seed)
        return [{k: r.draw(rng) for k, r in self.ranges.items()} for _ in range(self.count)]


@dataclass(frozen=True, kw_only=True)
class TuneSpec:
    """The ``[tune]`` table (see the module docstring and :mod:`cosim.tools.sweep.tuning`)."""

    trials: int
    seed: int
    ranges: Mapping[str, ParamRange]
    parallel: int = 2
    startup_trials: int = 8
    time_factor: float = 1.05
    start_presets: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        positive_int(self.trials, "tune.trials")
        _check_start_presets(self.start_presets, self.ranges)
        positive_int(self.parallel, "tune.parallel")
        positive_int(self.startup_trials, "tune.startup_trials")
        _seed(self.seed, "tune.seed")
        if not self.ranges:
            raise SweepConfigError("tune: expected at least one 'COMPONENT.PARAMETER' = { low, high } range")
        v = self.time_factor
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 1.0:
            raise SweepConfigError(f"tune.time_factor: expected a finite number >= 1, got {v!r}")


def _check_start_presets(names: Any, ranges: Mapping[str, ParamRange]) -> None:
    """tune.start_presets: known weight presets whose ranged weights lie inside their ranges."""
    from fmu_controller.errors import MpcConfigError
    from fmu_controller.weight_presets import preset

    if not isinstance(names, tuple) or not all(isinstance(n, str) for n in names):
        raise SweepConfigError(f"tune.start_presets: expected a list of weight preset names, got {names!r}")
    for name in names:
        try:
            weights = preset(name)
        except MpcConfigError as exc:
            raise SweepConfigError(f"tune.start_presets: {exc}") from None
        unranged = [f"controller.{k}" for k in weights if f"controller.{k}" not in ranges]
        if unranged:  # a trial is its ranged parameters: the queued point would not be the preset
            raise SweepConfigError(f"tune.start_presets: preset {name!r} sets {unranged}, which [tune] does not "
                                   f"range: expected a range for each weight the preset sets")
        for key, r in ranges.items():
            value = weights.get(key.removeprefix("controller."))
            if key.startswith("controller.") and value is not None and not r.low <= value <= r.high:
                raise SweepConfigError(f"tune.start_presets: preset {name!r} sets {key} = {value!r}, expected a "
                                       f"value inside its range [{r.low!r}, {r.high!r}]")


@dataclass(frozen=True, kw_only=True)
class SweepConfig:
    """A loaded, checked sweep file: the systems and exactly one of grid, random, tune."""

    path: Path
    name: str
    systems: tuple[Path, ...]
    stop_time_s: float | None = None
    timeout_s: float | None = None
    grid: Mapping[str, tuple[ParamValue, ...]] = field(default_factory=dict)
    random: RandomSpec | None = None
    tune: TuneSpec | None = None

    def __post_init__(self) -> None:
        given = [k for k, v in (("grid", self.grid), ("random", self.random), ("tune", self.tune)) if v]
        if len(given) != 1:
            raise SweepConfigError(f"{self.path}: expected exactly one of [grid], [random], [tune], got "
                                   f"{given or 'none'}")
        if not self.systems:
            raise SweepConfigError(f"{self.path}: expected 'system' or 'systems'")
        for name in ("stop_time_s", "timeout_s"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)
                                  or v <= 0):
                raise SweepConfigError(f"{self.path}: {name}: expected a positive number of seconds, got {v!r}")

    @property
    def varied(self) -> tuple[str, ...]:
        """The varied parameter names, in file order."""
        if self.grid:
            return tuple(self.grid)
        spec = self.random or self.tune
        assert spec is not None  # __post_init__: exactly one is given
        return tuple(spec.ranges)

    def parameter_sets(self) -> list[dict[str, ParamValue]]:
        """The grid's product or the random draws (``[tune]``'s come from its sampler, trial by trial)."""
        if self.grid:
            keys = list(self.grid)
            return [dict(zip(keys, combo)) for combo in itertools.product(*self.grid.values())]
        if self.random is not None:
            return self.random.parameter_sets()
        raise SweepConfigError(f"{self.path}: a [tune] sweep proposes its parameter sets trial by trial")


def override(name: str, value: ParamValue) -> str:
    """``"COMPONENT.PARAMETER=VALUE"`` with VALUE a TOML scalar (for load_system and ``--set``)."""
    if isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, float):
        text = repr(value) if math.isfinite(value) else ("nan" if math.isnan(value) else
                                                         ("inf" if value > 0 else "-inf"))
    elif isinstance(value, int):
        text = str(value)
    else:
        text = json.dumps(value)
    return f"{name}={text}"


# --- reading the file ----------------------------------------------------------------------------

def load_sweep(path: Path | str, *, fmu_dir: Path = DEFAULT_FMU_DIR) -> SweepConfig:
    """Load a sweep file and check its parameters against the base systems' FMUs.

    Raises:
        SweepConfigError: an unknown key, a missing or bad value, a parameter the base system does
            not have (the message names the file and the key).
    """
    path = Path(path).resolve()
    doc = _read_toml(path)
    systems = _systems(path, doc)
    name = doc.get("name", path.stem)
    if not isinstance(name, str) or not name or "/" in name:
        raise SweepConfigError(f"{path}: name: expected a non-empty name without '/', got {name!r}")
    grid = _grid(path, doc["grid"]) if "grid" in doc else {}
    random = _random_spec(path, doc["random"]) if "random" in doc else None
    tune = _tune_spec(path, doc["tune"]) if "tune" in doc else None
    cfg = SweepConfig(path=path, name=name, systems=systems, stop_time_s=doc.get("stop_time_s"),
                      timeout_s=doc.get("timeout_s"), grid=grid, random=random, tune=tune)
    _check_parameters(cfg, Path(fmu_dir))
    return cfg


def _read_toml(path: Path) -> dict[str, Any]:
    """The file's TOML document, its top-level keys checked."""
    doc = read_toml(path, "sweep file", SweepConfigError)
    for key in doc:
        if key not in _TOP_KEYS:
            raise SweepConfigError(f"{path}: unknown key {key!r} (expected one of {list(_TOP_KEYS)})")
    return doc


def _systems(path: Path, doc: Mapping[str, Any]) -> tuple[Path, ...]:
    """``system`` or ``systems``, resolved against the sweep file's folder; each must exist."""
    if ("system" in doc) == ("systems" in doc):
        raise SweepConfigError(f"{path}: expected exactly one of 'system' (a path) or 'systems' (a list)")
    raw = [doc["system"]] if "system" in doc else doc["systems"]
    if not isinstance(raw, list) or not raw or not all(isinstance(s, str) for s in raw):
        raise SweepConfigError(f"{path}: {'system' if 'system' in doc else 'systems'}: expected a path or a "
                               f"list of paths (relative to the sweep file), got {raw!r}")
    systems = tuple((path.parent / s).resolve() for s in raw)
    for s in systems:
        if not s.is_file():
            raise SweepConfigError(f"{path}: system {s} does not exist")
    return systems


def _flatten(table: Mapping[str, Any], reserved: Sequence[str], is_leaf: Callable[[Any], bool]) -> dict[str, Any]:
    """``{"controller.w_t": v}`` or the dotted-key form ``{"controller": {"w_t": v}}`` -> flat keys."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        if key in reserved:
            continue
        if "." not in key and isinstance(value, dict) and not is_leaf(value):
            for sub, v in value.items():
                out[f"{key}.{sub}"] = v
        else:
            out[key] = value
    return out


def _grid(path: Path, table: Any) -> dict[str, tuple[ParamValue, ...]]:
    """The ``[grid]`` table: a non-empty list of scalars per ``COMPONENT.PARAMETER``."""
    if not isinstance(table, dict):
        raise SweepConfigError(f"{path}: grid: expected a table, got {table!r}")
    grid: dict[str, tuple[ParamValue, ...]] = {}
    for key, values in _flatten(table, (), lambda v: False).items():
        where = f"{path}: grid.{key}"
        if "." not in key:
            raise SweepConfigError(f"{path}: unknown key 'grid.{key}' (expected 'COMPONENT.PARAMETER')")
        if not isinstance(values, list) or not values:
            raise SweepConfigError(f"{where}: expected a non-empty list of values, got {values!r}")
        if not all(isinstance(v, (bool, int, float, str)) for v in values):
            raise SweepConfigError(f"{where}: expected scalar values, got {values!r}")
        grid[key] = tuple(values)
    return grid


def _parse_range(value: Any, where: str) -> ParamRange:
    if not isinstance(value, dict):
        raise SweepConfigError(f"{where}: expected {{ low = ..., high = ..., log = true|false }}, got {value!r}")
    unknown = [k for k in value if k not in _RANGE_KEYS]
    if unknown:
        raise SweepConfigError(f"{where}: unknown key {unknown[0]!r} (expected {list(_RANGE_KEYS)})")
    missing = [k for k in ("low", "high") if k not in value]
    if missing:
        raise SweepConfigError(f"{where}: missing {missing}")
    try:
        return ParamRange(low=value["low"], high=value["high"], log=value.get("log", False))
    except SweepConfigError as exc:
        raise SweepConfigError(f"{where}: {exc}") from None


def _ranges(path: Path, kind: str, table: Any, reserved: Sequence[str]) -> dict[str, ParamRange]:
    """The ``COMPONENT.PARAMETER = { low, high, log }`` entries of the ``[random]`` or ``[tune]`` table."""
    if not isinstance(table, dict):
        raise SweepConfigError(f"{path}: {kind}: expected a table, got {table!r}")
    ranges = {}
    for key, value in _flatten(table, reserved, lambda v: "low" in v or "high" in v).items():
        if "." not in key:
            raise SweepConfigError(f"{path}: unknown key '{kind}.{key}' (expected one of {list(reserved)} "
                                   f"or 'COMPONENT.PARAMETER' = {{ low, high }})")
        ranges[key] = _parse_range(value, f"{path}: {kind}.{key}")
    return ranges


def _required(table: Mapping[str, Any], kind: str, keys: Sequence[str]) -> None:
    for k in keys:
        if k not in table:
            raise SweepConfigError(f"{kind}.{k}: required")


def _random_spec(path: Path, table: Any) -> RandomSpec:
    ranges = _ranges(path, "random", table, _RANDOM_KEYS)
    try:
        _required(table, "random", ("count", "seed"))
        return RandomSpec(count=table["count"], seed=table["seed"], ranges=ranges)
    except SweepConfigError as exc:
        raise SweepConfigError(f"{path}: {exc}") from None


def _tune_spec(path: Path, table: Any) -> TuneSpec:
    ranges = _ranges(path, "tune", table, _TUNE_KEYS)
    try:
        _required(table, "tune", ("trials", "seed"))
        optional = {k: table[k] for k in ("parallel", "startup_trials", "time_factor") if k in table}
        if "start_presets" in table:
            presets = table["start_presets"]
            optional["start_presets"] = tuple(presets) if isinstance(presets, list) else presets
        return TuneSpec(trials=table["trials"], seed=table["seed"], ranges=ranges, **optional)
    except SweepConfigError as exc:
        raise SweepConfigError(f"{path}: {exc}") from None


def _check_parameters(cfg: SweepConfig, fmu_dir: Path) -> None:
    """Every varied value (grid) or range bound against every system's FMUs, via load_system."""
    from cosim.core.system import load_system

    if cfg.grid:
        probes = [{k: v[0] for k, v in cfg.grid.items()}]
        for k, values in cfg.grid.items():
            probes += [{k: v} for v in values[1:]]
    else:
        spec = cfg.random or cfg.tune
        assert spec is not None
        probes = [{k: r.low for k, r in spec.ranges.items()}, {k: r.high for k, r in spec.ranges.items()}]
    table = "grid" if cfg.grid else ("random" if cfg.random else "tune")
    for system in cfg.systems:
        for probe in probes:
            try:
                load_system(system, overrides=[override(k, v) for k, v in probe.items()],
                            stop_time_s=cfg.stop_time_s, fmu_dir=fmu_dir, override_prefix=f"{table}.")
            except ConfigError as exc:
                raise SweepConfigError(f"{cfg.path}: the parameters do not fit {system}: {exc}") from exc
