"""Where things are: the repository root and the default FMU folder."""

from __future__ import annotations

from pathlib import Path

#: The repository root (the project is installed editable from it).
REPO_ROOT = Path(__file__).resolve().parents[2]
#: Where ``python -m cosim build`` puts FMUs and where systems look for them by default.
DEFAULT_FMU_DIR = REPO_ROOT / "build" / "fmus"
