"""Compiling one C source with the system compiler into the cache, once per content.

Shared by our C importer (:mod:`cosim.tools.c_host`) and the native library of our FMUs
(:mod:`cosim.packaging.fmu_binary`). The output is named by a digest of the source, the flags and
whatever else the caller says it depends on, written under a temporary name and renamed into
place, so concurrent builders never see a half-written file and a stale one is never reused.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import tempfile
from pathlib import Path
from typing import Sequence

from cosim.packaging.platforms import LINUX64, platform

COMPILE_TIMEOUT_S = 120.0


class CompileError(RuntimeError):
    """No C compiler, or the compiler failed (its message included)."""


def compile_cached(source: Path, stem: str, flags: Sequence[str], *, suffix: str = "", depends_on: bytes = b"",
                   cache_dir: Path | None = None, target_platform: str = LINUX64.name) -> Path:
    """``cache/<stem>_<digest><suffix>`` compiled from ``source`` with ``cc <flags> source -o out``.

    ``flags`` go before the source, except those starting with ``-l`` (libraries), which follow it.
    ``target_platform`` (a key of :data:`cosim.packaging.platforms.PLATFORMS`) picks the compiler
    and adds that platform's flags; it is part of the digest, so each platform has its own file.

    Raises:
        CompileError: no compiler (``cc``, ``gcc`` or ``$CC``; a cross compiler: its name) or a failed compile.
        ValueError: an unknown ``target_platform``.
    """
    from fmu_controller.compiled_function import default_cache_dir

    target_spec = platform(target_platform)
    source = Path(source)
    flags = [*flags, *target_spec.flags]
    before = [f for f in flags if not f.startswith("-l")]
    libs = [f for f in flags if f.startswith("-l")]
    digest = hashlib.sha256(source.read_bytes() + "\0".join(flags).encode() + b"\0" + depends_on
                            + b"\0" + target_spec.name.encode()).hexdigest()[:16]
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    target = cache / f"{stem}_{digest}{suffix}"
    if target.is_file():
        return target
    compiler = target_spec.compiler_path()
    if compiler is None:
        raise CompileError("no C compiler found (cc, gcc; or set CC)" if target_spec.native else
                           f"no {target_spec.compiler} found: {target_spec.name} is not built here")
    cache.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=cache) as tmp:
        out = Path(tmp) / target.name
        done = subprocess.run([compiler, *before, str(source), "-o", str(out), *libs], capture_output=True,
                              text=True, timeout=COMPILE_TIMEOUT_S)
        if done.returncode != 0:
            raise CompileError(f"compiling {source.name} with {compiler} failed ({done.returncode}):\n"
                               f"{done.stderr.strip()[:2000]}")
        os.replace(out, target)  # atomic
    return target
