"""Show that the tests kill every mutant of the native controller in this directory (*.patch).

Each mutant is applied to a scratch copy of the tree (its tracked and untracked, not ignored,
files), where the tests then run and build their FMUs from the mutated C; a mutant is killed when
at least one test fails. Prints the failing tests of each mutant; exits 1 if one survives.

Not part of the default test run: a mutant costs a build of the session's FMUs and its tests
(~6 min each with the default tests on a 2-core machine, ~1 min with the property tests alone).

    python tests/native/mutants/run.py                       # every mutant, the default tests
    python tests/native/mutants/run.py --mutant accel_bound_sign --tests tests/native/test_core_properties.py
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[2]
#: The property tests of the native core and the existing tests that drive its C.
DEFAULT_TESTS = ("tests/native", "tests/reliability/test_reliability_garbage_inputs.py",
                 "tests/reliability/test_reliability_native_solver_faults.py")
APPLY_CHECK = "tests/native/test_mutants_apply.py"
RUN_TIMEOUT_S = 3600


def mutant_patches() -> dict[str, Path]:
    """The mutants, by name (the patch file's stem)."""
    return {p.stem: p for p in sorted(HERE.glob("*.patch"))}


def copy_tree(dest: Path) -> None:
    """The tree's tracked and untracked (not ignored) files into ``dest``."""
    listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                            capture_output=True, check=True).stdout.decode().split("\0")
    for name in filter(None, listed):
        source = ROOT / name
        if source.is_file():  # a tracked file deleted in the work tree is not copied
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, dest / name)


def failing_tests(patch: Path, tests: list[str]) -> list[str]:
    """The node ids that fail with ``patch`` applied (empty: the mutant survived)."""
    with tempfile.TemporaryDirectory(prefix=f"mutant_{patch.stem}_") as tmp:
        scratch = Path(tmp) / "tree"
        copy_tree(scratch)
        applied = subprocess.run(["git", "apply", str(patch)], cwd=scratch, capture_output=True, text=True)
        if applied.returncode != 0:
            raise SystemExit(f"{patch.name} no longer applies to the tree: {applied.stderr.strip()}")
        env = {**os.environ, "PYTHONPATH": str(scratch)}
        # the check that the patches apply fails on a mutated tree by construction: not a kill
        cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rfE", "--tb=no",
               f"--ignore={APPLY_CHECK}", *tests]
        done = subprocess.run(cmd, cwd=scratch, env=env, capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    failed = re.findall(r"^(?:FAILED|ERROR) (\S+)", done.stdout, flags=re.MULTILINE)
    if done.returncode not in (0, 1) or (done.returncode == 1) != bool(failed):
        raise SystemExit(f"{patch.stem}: pytest ended with {done.returncode}:\n{done.stdout[-3000:]}{done.stderr[-2000:]}")
    return sorted(set(failed))


def main(argv: list[str] | None = None) -> int:
    patches = mutant_patches()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mutant", action="append", choices=sorted(patches), help="a mutant (default: all)")
    parser.add_argument("--tests", nargs="+", default=list(DEFAULT_TESTS), help="pytest paths, from the tree's root")
    args = parser.parse_args(argv)
    survivors = []
    for name in args.mutant or sorted(patches):
        failed = failing_tests(patches[name], args.tests)
        print(f"{name}: {'killed by ' + str(len(failed)) + ' failing tests' if failed else 'SURVIVED'}", flush=True)
        for node in failed:
            print(f"    {node}", flush=True)
        if not failed:
            survivors.append(name)
    return 1 if survivors else 0


if __name__ == "__main__":
    sys.exit(main())
