"""The core's per-horizon buffers are sized by per-stage counts in nm_types.h: they must be the
Python problem's, for every horizon (a row count above them overran ``row_shift`` and ``lam_a``
from N = 25 on, before these counts existed)."""

from __future__ import annotations

import re

import pytest

from fmu_controller.mpc_problem import decision_layout, row_count
from tests.native.native_lib import NATIVE_DIR


def _define(name: str) -> int:
    match = re.search(rf"#define {name} (\d+)", (NATIVE_DIR / "nm_types.h").read_text())
    assert match, name
    return int(match.group(1))


@pytest.mark.parametrize("n", [1, 10, 25, 30, 40])
def test_the_per_stage_counts_are_the_python_problems(n):
    assert decision_layout(n).size == _define("NM_Z_PER_STAGE") * n
    assert row_count(n) == _define("NM_ROWS_PER_STAGE") * n
    assert n <= _define("NM_MAX_N")
