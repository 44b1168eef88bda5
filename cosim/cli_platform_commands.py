"""``python -m cosim platform-check``: TendonMpcNative.fmu's binaries against linux64 on test 2.

``platform-check [--fmu-dir DIR] [--platforms linux64,win64,aarch64] [--stop-time S] [--work DIR]``:
the linux64 closed loop of test 2 in our C host, then the controller replayed on each platform
in the C host built for it, win64 under wine, aarch64 under qemu-aarch64
(:mod:`cosim.tools.platform_check`). One ``PASS``/``FAIL``/``SKIP`` line per platform with the
largest differences; exit 0 when every platform ran and gave the linux64 commands to 1e-9 rad,
else the number of platforms that failed or could not run (their tools missing: the line says
what to install). Needs ``python -m cosim build`` first (the FMUs in DIR).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Callable, Mapping

from cosim.core.paths import DEFAULT_FMU_DIR


def add_platform_check(sub: argparse._SubParsersAction) -> None:
    """``platform-check``'s arguments."""
    from cosim.packaging.platforms import PLATFORMS

    pc = sub.add_parser("platform-check", help="TendonMpcNative.fmu on win64 (wine) and aarch64 (qemu) against linux64")
    pc.add_argument("--fmu-dir", type=Path, default=DEFAULT_FMU_DIR, help="where the built FMUs are")
    pc.add_argument("--platforms", default=",".join(PLATFORMS), help=f"comma-separated ({','.join(PLATFORMS)})")
    pc.add_argument("--stop-time", type=float, default=30.0, dest="stop_time_s", help="seconds of test 2 (30)")
    pc.add_argument("--work", type=Path, default=None, help="keep the runs' files here (default: a temp dir)")


def _platform_check(args: argparse.Namespace) -> int:
    from cosim.core.errors import ConfigError
    from cosim.packaging.platforms import platform
    from cosim.tools.platform_check import check_platforms, report_line

    names = [n.strip() for n in args.platforms.split(",") if n.strip()]
    try:
        for name in names:
            platform(name)
    except ValueError as exc:
        raise ConfigError(f"--platforms: {exc}") from None
    with tempfile.TemporaryDirectory(prefix="cosim_platform_check_") as tmp:
        results = check_platforms(args.fmu_dir, args.work or Path(tmp), platforms=names, stop_time_s=args.stop_time_s)
    for r in results:
        print(report_line(r))
    return sum(not r.passed for r in results)


PLATFORM_COMMANDS: Mapping[str, Callable[[argparse.Namespace], int]] = {"platform-check": _platform_check}
