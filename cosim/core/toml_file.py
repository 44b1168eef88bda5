"""Reading a configuration file as TOML, with the error every configuration loader raises."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from cosim.core.errors import ConfigError


def read_toml(path: Path, kind: str, error: type[ConfigError] = ConfigError) -> dict[str, Any]:
    """The TOML document in ``path``; ``error`` naming the file (``kind``: "system file", ...) if
    it does not exist or is not valid TOML."""
    if not path.is_file():
        raise error(f"{kind} {path} does not exist")
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: not valid TOML: {exc}") from exc
