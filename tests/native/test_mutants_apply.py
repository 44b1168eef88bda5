"""The mutants of tests/native/mutants (run there by run.py, outside the default run) still apply to
the tree, so the claim that the tests kill them can be re-run. ~0.1 s."""

from __future__ import annotations

import shutil
import subprocess

import pytest

from tests.native.mutants.run import ROOT, mutant_patches

#: The answer check off, the braking distance dropped, one bound sign flipped, and one of the
#: supervisor (its torque run one step too long).
MUTANTS = ("accel_bound_sign", "answer_check_off", "braking_rows_dropped", "torque_steps_off_by_one")


def test_the_mutants_are_there():
    assert tuple(mutant_patches()) == MUTANTS


@pytest.mark.parametrize("name", MUTANTS)
def test_each_mutant_applies_to_the_native_sources(name):
    if shutil.which("git") is None:
        pytest.skip("no git: the mutants are applied with git apply")
    patch = mutant_patches()[name]
    done = subprocess.run(["git", "apply", "--check", str(patch)], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, f"{patch.name}: {done.stderr}"
    touched = subprocess.run(["git", "apply", "--numstat", str(patch)], cwd=ROOT, capture_output=True, text=True)
    assert all(line.split("\t")[2].startswith("fmu_controller/native/") for line in touched.stdout.splitlines())
