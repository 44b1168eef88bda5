"""DAQP's allocations through the QP's arena (nm_daqp_arena.c): while an arena is current its
blocks are handed out (aligned, apart, calloc's zeroed even where a previous call wrote), a
call that does not fit falls back to malloc and grows the arena for the next, and with no arena
current the functions are the C library's. The solves through it are test_qp.py's."""

from __future__ import annotations

import ctypes

import pytest

from tests.native.c_types import ctypes_struct
from tests.native.native_lib import build_library


Arena = ctypes_struct("nm_daqp_arena")


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    lib = build_library(tmp_path_factory.mktemp("arena"), ["nm_daqp_arena.c"], name="arena")
    arena_p = ctypes.POINTER(Arena)
    for name in ("nm_daqp_arena_begin", "nm_daqp_arena_end", "nm_daqp_arena_free"):
        getattr(lib, name).argtypes = [arena_p]
    lib.nm_daqp_malloc.restype = lib.nm_daqp_calloc.restype = ctypes.c_void_p
    lib.nm_daqp_malloc.argtypes = [ctypes.c_size_t]
    lib.nm_daqp_calloc.argtypes = [ctypes.c_size_t, ctypes.c_size_t]
    lib.nm_daqp_free.argtypes = [ctypes.c_void_p]
    return lib


def _call(lib, arena: Arena, sizes: list[int], *, dirty: bool = False) -> list[int]:
    """One solve's worth of allocations (every other one calloc), written to, then freed."""
    lib.nm_daqp_arena_begin(ctypes.byref(arena))
    blocks = []
    for i, size in enumerate(sizes):
        p = lib.nm_daqp_calloc(size // 8, 8) if i % 2 else lib.nm_daqp_malloc(size)
        assert p
        if i % 2:
            assert bytes((ctypes.c_ubyte * size).from_address(p)) == bytes(size), "calloc's block is zero"
        if dirty:
            ctypes.memset(p, 0xAB, size)
        blocks.append(p)
    for p in blocks:
        lib.nm_daqp_free(p)
    lib.nm_daqp_arena_end(ctypes.byref(arena))
    return blocks


def _base(arena: Arena) -> int | None:
    """The arena's block as an address (its field is an unsigned char *)."""
    return ctypes.cast(arena.base, ctypes.c_void_p).value


def test_the_arena_serves_a_call_after_it_has_grown(lib):
    arena = Arena()
    sizes = [480, 8, 4800, 28800, 24, 96, 1000]
    # empty arena: all from malloc (written to: a block from no arena would crash), then grown.
    # Those blocks are freed before the arena grows, so its memory may be theirs: where they lay
    # says nothing (it depends on the heap the earlier tests of the session left).
    _call(lib, arena, sizes, dirty=True)
    assert arena.cap >= arena.need >= sum(sizes)
    second = _call(lib, arena, sizes)  # calloc after dirty blocks: still zero (checked in _call)
    second = _call(lib, arena, sizes, dirty=True)
    assert all(_base(arena) <= p < _base(arena) + arena.cap for p in second)
    assert all(p % 64 == 0 for p in second)
    spans = sorted(zip(second, sizes))
    assert all(a + size <= b for (a, size), (b, _) in zip(spans, spans[1:])), "blocks overlap"
    base, cap = _base(arena), arena.cap
    grown = _call(lib, arena, sizes + [100000])  # more than fits: that block from malloc, then room
    assert all(base <= p < base + cap for p in grown[:-1]) and not base <= grown[-1] < base + cap
    assert arena.cap >= sum(sizes) + 100000
    lib.nm_daqp_arena_free(ctypes.byref(arena))
    assert _base(arena) is None and arena.cap == 0


def test_without_a_current_arena_the_c_library_allocates(lib):
    p = lib.nm_daqp_malloc(64)
    q = lib.nm_daqp_calloc(4, 8)
    assert p and q and bytes((ctypes.c_ubyte * 32).from_address(q)) == bytes(32)
    lib.nm_daqp_free(p)
    lib.nm_daqp_free(q)
    lib.nm_daqp_free(None)
