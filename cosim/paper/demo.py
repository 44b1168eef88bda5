"""``python -m cosim demo``: the whole job on embedded defaults, from source tree to Table II.

Steps: build every registered FMU (:func:`cosim.packaging.fmu_build.build_all`, one FMU at a time so
one that fails to build does not hide the others) and TendonMpcNative.fmu (when a C compiler is
there), validate the folder, then run the seven Table II tests (:func:`cosim.paper.table2.run_table2`) and show the table. When the controller
(``TendonMpc.fmu``) or the plant (``MicroIgesPlant.fmu``) cannot be built, the demo says why and
fails. Messages go to ``say`` (the CLI passes ``print``; default: logging).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from cosim.core.errors import BuildError
from cosim.core.paths import DEFAULT_FMU_DIR
from cosim.packaging.fmu_build import REGISTRY, BuildOutcome, build_all, check_dir
from cosim.paper.scenarios import CONTROLLER_FMU, PLANT_FMU

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class DemoResult:
    """What the demo did: the exit code, the builds, and the Table II markdown (None when the
    tests could not run)."""

    exit_code: int
    builds: tuple[BuildOutcome, ...]
    validation_problems: int
    table_md: Path | None = None


def _build_each(fmu_dir: Path, say: Callable[[str], None]) -> list[BuildOutcome]:
    outcomes = []
    for spec in REGISTRY:
        try:
            (outcome,) = build_all(fmu_dir, specs=[spec])
        except BuildError as exc:
            outcome = BuildOutcome(name=spec.name, path=None, skipped=f"build failed: {exc}")
        if outcome.path is not None:
            say(f"built {outcome.path} ({len(outcome.problems)} validation problems)")
        else:
            say(f"not built {spec.name}: {outcome.skipped}")
        outcomes.append(outcome)
    outcomes.append(_build_native(fmu_dir, say))
    return outcomes


def _build_native(fmu_dir: Path, say: Callable[[str], None]) -> BuildOutcome:
    """TendonMpcNative.fmu beside the others, as ``cosim build`` does (Table II does not need it:
    a machine without a C compiler, or a failed native build, is said and the demo goes on)."""
    from cosim.packaging.native_fmu import NAME, NoCompilerError, build_native_fmu

    try:
        outcome = build_native_fmu(fmu_dir)
    except NoCompilerError as exc:
        say(f"skipped {NAME}.fmu: {exc}")
        return BuildOutcome(name=NAME, path=None, skipped=str(exc))
    except BuildError as exc:
        say(f"not built {NAME}: build failed: {exc}")
        return BuildOutcome(name=NAME, path=None, skipped=f"build failed: {exc}")
    say(f"built {outcome.path} ({len(outcome.problems)} validation problems)")
    return outcome


def run_demo(out_dir: Path = Path("results"), *, fmu_dir: Path = DEFAULT_FMU_DIR, jobs: int = 2,
             say: Callable[[str], None] = log.info) -> DemoResult:
    """Build, check and run Table II (see the module docstring); never raises for a failed test
    or build.

    Exit code: 0 when every test completed, 1 when a test failed or the controller or the plant
    could not be built.
    """
    out_dir, fmu_dir = Path(out_dir), Path(fmu_dir)
    builds = _build_each(fmu_dir, say)
    problems = 0
    if fmu_dir.is_dir():
        for path, found in check_dir(fmu_dir).items():
            problems += len(found)
            say(f"check {path.name}: {len(found)} problems" + "".join(f"\n  {p}" for p in found))
    built = {o.name for o in builds if o.path is not None}
    ctl_name, plant_name = Path(CONTROLLER_FMU).stem, Path(PLANT_FMU).stem
    if ctl_name in built and plant_name in built:
        from cosim.paper.table2 import run_table2, table2_console

        say(f"running the Table II tests ({jobs} at a time) into {out_dir} ...")
        result = run_table2(out_dir, jobs=jobs, fmu_dir=fmu_dir, progress=True,
                            on_done=lambda o: say(f"test {o.test}: {o.error or 'done'} in {o.wall_time_s:.0f} s"))
        say(table2_console(result.rows, details=str(result.md_path)))
        say(result.files_line())
        return DemoResult(exit_code=0 if result.all_completed else 1, builds=tuple(builds),
                          validation_problems=problems, table_md=result.md_path)

    why = {o.name: o.skipped for o in builds}
    for name in sorted({ctl_name, plant_name} - built):
        say(f"{name}.fmu cannot be built ({why.get(name, 'not in cosim.packaging.fmu_build.REGISTRY')}); Table II needs it")
    return DemoResult(exit_code=1, builds=tuple(builds), validation_problems=problems)
