"""A casadi Function of one dense vector, run as generated C when a C compiler is available.

The controller evaluates its QP pieces every 10 ms. Interpreted, the casadi virtual machine costs
~10 ns per instruction plus the Python call and the DM conversion of the result; the same
function generated as C, compiled once and called through ctypes on preallocated numpy buffers
costs a few µs of call overhead (measured on the shared 2-core machine for the 21k-instruction
QP-parts function: ~190 µs interpreted, ~15 µs compiled).

Compiled libraries are keyed by a hash of the generated source, the compiler flags and the
casadi version. They are looked up in the on-disk cache, where every process that builds the
same function (tests, the bench, sweeps) compiles it once. The library is written under a temporary name and renamed
into place, so concurrent builders never load a half-written file. No compiler, a failed
compile or ``TENDON_MPC_NO_COMPILE=1`` fall back to the interpreted Function (same numbers,
slower); :attr:`CompiledVectorFunction.compiled` and ``.reason`` say which one runs. A function
may come with its own hand-written C source (same calling convention) and compiler flags, which
then replace the generated code in the key and the library.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

#: Environment variable naming the cache directory of compiled functions.
CACHE_ENV = "TENDON_MPC_CACHE_DIR"
#: Environment variable that, set to 1, keeps every function interpreted (for tests of that path).
NO_COMPILE_ENV = "TENDON_MPC_NO_COMPILE"
#: Measured on this machine for the 21k-instruction QP-parts function (straight-line code, one
#: local per instruction): -O1 compiles in 10 s and runs in 14.5 µs; without the three tree
#: passes below that scale worst with the function length, 4.5 s and 15 µs; -O0 2 s and 32 µs.
COMPILE_FLAGS: tuple[str, ...] = ("-O1", "-fno-tree-dominator-opts", "-fno-tree-fre", "-fno-tree-pre", "-fPIC",
                                  "-shared")
COMPILE_TIMEOUT_S = 300.0


#: Libraries this process already resolved: (id of the Function, cache dir, digest of the
#: hand-written source and flags) -> (Function, path).
_LIBRARIES: dict[tuple[int, str, str], tuple[Any, Path]] = {}


def default_cache_dir() -> Path:
    """``$TENDON_MPC_CACHE_DIR``, else ``$XDG_CACHE_HOME/tendon-mpc-cosim``, else ``~/.cache/tendon-mpc-cosim``."""
    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "tendon-mpc-cosim"


class CompiledVectorFunction:
    """``f(p) -> out``: a casadi Function with one dense column input and one dense column output.

    :meth:`__call__` returns the same output buffer every call (overwritten by the next call):
    copy what must outlive the next call. ``cache_dir`` None: :func:`default_cache_dir`.
    Raises ValueError if the function has another signature.
    """

    def __init__(self, fn: Any, *, cache_dir: str | Path | None = None, source: str | None = None,
                 flags: tuple[str, ...] = COMPILE_FLAGS, label: str | None = None) -> None:
        if fn.n_in() != 1 or fn.n_out() != 1:
            raise ValueError(f"fn: expected one input and one output, got {fn.n_in()} and {fn.n_out()}")
        for kind, sp in (("input", fn.sparsity_in(0)), ("output", fn.sparsity_out(0))):
            if not (sp.is_dense() and sp.size2() == 1):
                raise ValueError(f"fn: expected a dense column {kind}, got shape {sp.shape} with {sp.nnz()} entries")
        self.fn = fn
        #: What the compile messages call it (default: the function's name).
        self.label = label or fn.name()
        # A hand-written C ``source`` (casadi's calling convention, function named fn.name()) runs
        # instead of the generated code; ``fn`` stays the interpreted fallback and the reference.
        self._source = source
        self._flags = tuple(flags)
        self.n_in, self.n_out = fn.size1_in(0), fn.size1_out(0)
        self._in = np.zeros(self.n_in)
        self._out = np.zeros(self.n_out)
        self.compiled = False
        self.reason = ""
        self.library: Path | None = None  # the shared library in use, when compiled
        self._call = None
        if os.environ.get(NO_COMPILE_ENV) == "1":
            self.reason = f"{NO_COMPILE_ENV}=1"
            return
        try:
            self._load(Path(cache_dir) if cache_dir is not None else default_cache_dir())
            self.compiled = True
        except (OSError, RuntimeError, subprocess.SubprocessError, AttributeError) as exc:
            self.reason = f"{type(exc).__name__}: {exc}"
            log.warning("casadi function %s runs interpreted (slower): %s", fn.name(), self.reason)

    def __call__(self, p: np.ndarray) -> np.ndarray:
        if self._call is None:
            self._out[:] = np.asarray(self.fn(p)).ravel()
            return self._out
        self._in[:] = p
        if self._call() != 0:
            raise RuntimeError(f"compiled casadi function {self.fn.name()} returned an error")
        return self._out

    @property
    def input(self) -> np.ndarray:
        """The input buffer :meth:`call_in_place` reads: callers that keep constant parts of the
        input (e.g. weights) write those once and then only the parts that change."""
        return self._in

    @property
    def output(self) -> np.ndarray:
        """The output buffer every call overwrites."""
        return self._out

    def call_in_place(self) -> np.ndarray:
        """Evaluate on the current contents of :attr:`input`; returns :attr:`output`."""
        if self._call is None:
            self._out[:] = np.asarray(self.fn(self._in)).ravel()
        elif self._call() != 0:
            raise RuntimeError(f"compiled casadi function {self.fn.name()} returned an error")
        return self._out

    # --- building ---------------------------------------------------------------------------------

    def _load(self, cache_dir: Path) -> None:
        import casadi as ca

        name = self.fn.name()
        # The same Function may be built from casadi's C or from a hand-written source, with other
        # flags: both belong to the key, or one would be handed the other's library.
        variant = hashlib.sha256("\n".join([self._source or "", *self._flags]).encode()).hexdigest()
        memo = (id(self.fn), str(cache_dir), variant)
        known = _LIBRARIES.get(memo)
        if known is not None and known[0] is self.fn and known[1].exists():
            lib_path = known[1]  # this process generated and hashed the source already (~0.1 s)
        else:
            source = self._source
            if source is None:
                gen = ca.CodeGenerator(name, {"with_header": False, "casadi_int": "long long int"})
                gen.add(self.fn)
                source = gen.dump()
            key = hashlib.sha256("\n".join([source, *self._flags, ca.__version__]).encode()).hexdigest()
            file_name = f"{name}_{key[:20]}.so"
            lib_path = cache_dir / file_name
            if not lib_path.exists():
                compiler = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
                if compiler is None:
                    raise OSError("no C compiler found (cc, gcc; or set CC)")
                self._compile_announced(compiler, source, cache_dir, lib_path)
            _LIBRARIES[memo] = (self.fn, lib_path)  # keeps fn alive: its id stays its own
        lib = ctypes.CDLL(str(lib_path))
        self._bind(lib, name)
        self.library = lib_path

    def _compile_announced(self, compiler: str, source: str, cache_dir: Path, lib_path: Path) -> None:
        """:meth:`_compile`, told before and after: the caller waits for it (seconds to a minute,
        the first time a horizon is used on a machine), so the wait must not be silent. Logged as
        warnings, the level a command line shows by default (``cosim run`` prints them on stderr)."""
        log.warning("compiling %s to C, once for this machine (cache: %s) ...", self.label, cache_dir)
        t0 = time.perf_counter()
        self._compile(compiler, source, cache_dir, lib_path, self._flags)
        log.warning("compiled %s in %.1f s (cache: %s)", self.label, time.perf_counter() - t0, cache_dir)

    @staticmethod
    def _compile(compiler: str, source: str, cache_dir: Path, lib_path: Path, flags: tuple[str, ...]) -> None:
        cache_dir.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=cache_dir) as tmp:
            src = Path(tmp) / "f.c"
            src.write_text(source)
            out = Path(tmp) / lib_path.name
            done = subprocess.run([compiler, *flags, str(src), "-o", str(out), "-lm"], capture_output=True,
                                  text=True, timeout=COMPILE_TIMEOUT_S)
            if done.returncode != 0:
                raise RuntimeError(f"{compiler} failed ({done.returncode}): {done.stderr.strip()[:500]}")
            os.replace(out, lib_path)  # atomic: another process sees no file or the whole library

    def _bind(self, lib: ctypes.CDLL, name: str) -> None:
        c_int64 = ctypes.c_longlong
        work = getattr(lib, f"{name}_work")
        work.restype = ctypes.c_int
        sizes = [c_int64() for _ in range(4)]
        if work(*[ctypes.byref(s) for s in sizes]) != 0:
            raise RuntimeError(f"{name}_work failed")
        n_arg, n_res, n_iw, n_w = (max(int(s.value), 1) for s in sizes)
        dptr = ctypes.POINTER(ctypes.c_double)
        self._arg = (dptr * n_arg)()
        self._res = (dptr * n_res)()
        self._arg[0] = self._in.ctypes.data_as(dptr)
        self._res[0] = self._out.ctypes.data_as(dptr)
        self._iw = (c_int64 * n_iw)()
        self._w = (ctypes.c_double * n_w)()
        fn = getattr(lib, name)
        fn.restype = ctypes.c_int
        fn.argtypes = [type(self._arg), type(self._res), type(self._iw), type(self._w), ctypes.c_int]
        self._lib = lib  # keep the library loaded as long as this object lives
        args = (self._arg, self._res, self._iw, self._w, 0)
        self._call = lambda: fn(*args)
