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
                   cache_dir: Path | None = None, target_platform: str = LINUX64.name,
                   include_dirs: Sequence[Path] = (), timeout_s: float = COMPILE_TIMEOUT_S) -> Path:
    """``cache/<stem>_<digest><suffix>`` compiled from ``source`` with ``cc <flags> source -o out``.

    ``flags`` go before the source, except those starting with ``-l`` (libraries), which follow it.
    ``target_platform`` (a key of :data:`cosim.packaging.platforms.PLATFORMS`) picks the compiler
    and adds that platform's flags; it is part of the digest, so each platform has its own file.
    ``include_dirs`` become ``-I`` flags; the content of every file in them is part of the digest,
    their paths are not (a build's temporary folder of generated headers still hits the cache).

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
                            + b"\0" + target_spec.name.encode() + _files_digest(include_dirs)).hexdigest()[:16]
    before += [f"-I{d}" for d in include_dirs]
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
                              text=True, timeout=timeout_s)
        if done.returncode != 0:
            raise CompileError(f"compiling {source.name} with {compiler} failed ({done.returncode}):\n"
                               f"{done.stderr.strip()[:2000]}")
        os.replace(out, target)  # atomic
    return target


def _files_digest(folders: Sequence[Path]) -> bytes:
    """The names and contents of the files directly in ``folders`` (what ``#include`` can reach there)."""
    h = hashlib.sha256()
    for folder in folders:
        for f in sorted(p for p in Path(folder).iterdir() if p.is_file()):
            h.update(f.name.encode() + b"\0" + f.read_bytes() + b"\0")
    return h.digest() if folders else b""
