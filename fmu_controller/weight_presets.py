"""Weight presets of the MPC: named sets of cost weights, written as data in
``fmu_controller/data/weight_presets.toml``, selected with ``MpcConfig.weights`` (the FMU's
``weights`` parameter).

``"paper"`` is the defaults of :class:`~fmu_controller.mpc_config.MpcConfig` (the paper's
weights, section IV-B) and is not written in the file: every other preset is a table there with
the weights it sets and a line saying how it was obtained (``obtained``). A preset sets only the
weights left at their defaults, so a sweep can still vary one weight around a preset.
"""

from __future__ import annotations

import functools
import tomllib
from pathlib import Path
from typing import Mapping

from fmu_controller.errors import MpcConfigError

#: The preset that is the defaults.
PAPER = "paper"
#: The fields a preset may set.
PRESET_FIELDS: tuple[str, ...] = ("w_p", "w_s", "w_t", "w_a", "w_sigma", "posture_weight")
#: Where the presets live (bundled into TendonMpc.fmu with the package).
PRESETS_FILE = Path(__file__).resolve().parent / "data" / "weight_presets.toml"


def load_presets(path: Path | None = None) -> dict[str, dict[str, float]]:
    """{name: {field: value}} of the presets file (default :data:`PRESETS_FILE`, read when called)."""
    return _load(Path(PRESETS_FILE if path is None else path))


@functools.lru_cache(maxsize=4)
def _load(path: Path) -> dict[str, dict[str, float]]:
    """{name: {field: value}} of the presets file; MpcConfigError naming the file and the key for
    anything but tables of known weights (numbers) and their ``obtained`` line."""
    try:
        doc = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise MpcConfigError(f"weight presets {path}: expected a readable TOML file ({exc})", field="weights") from exc
    presets: dict[str, dict[str, float]] = {}
    for name, table in doc.items():
        if name == PAPER or not isinstance(table, dict):
            raise MpcConfigError(f"weight presets {path}: {name!r}: expected a table of weights (and not "
                                 f"{PAPER!r}, the defaults)", field="weights")
        unknown = [k for k in table if k not in PRESET_FIELDS + ("obtained",)]
        if unknown or not isinstance(table.get("obtained"), str):
            raise MpcConfigError(f"weight presets {path}: [{name}]: expected the keys {list(PRESET_FIELDS)} and "
                                 f"'obtained' (a text), got {sorted(table)}", field="weights")
        presets[name] = {k: v for k, v in table.items() if k != "obtained"}
    return presets


def preset_names(path: Path | None = None) -> tuple[str, ...]:
    return (PAPER, *load_presets(path))


def preset(name: object, path: Path | None = None) -> Mapping[str, float]:
    """The weights of preset ``name`` ({} for "paper"); MpcConfigError naming the choices otherwise."""
    names = preset_names(path)
    if not isinstance(name, str) or name not in names:
        raise MpcConfigError(f"weights: expected one of {list(names)}, got {name!r}", field="weights")
    return {} if name == PAPER else load_presets(path)[name]
