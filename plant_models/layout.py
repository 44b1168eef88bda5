"""Named layouts of flat vectors: which entries of a 1-D array hold which named, shaped piece.

Every flat vector that crosses a boundary (a casadi function's input or output, an FMU's output
vector, the MPC's parameter vector) is declared once as a :class:`Layout` of ``(name, shape)``
pairs in order; the slices, the total size, packing by name and the reshaped views all come from
that one declaration, never from a count kept by hand. A layout is a read-only mapping from name
to slice, so ``layout["theta"]`` indexes a vector directly.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from typing import Any, Sequence

import numpy as np

Shape = tuple[int, ...]


class LayoutError(ValueError):
    """A layout declared or used wrongly (duplicate name, negative size, missing or extra piece)."""


class Layout(Mapping[str, slice]):
    """Pieces ``(name, shape)`` laid out one after the other (each piece row-major, numpy order).

    ``shape`` is an int (a 1-D piece) or a tuple of ints. Raises :class:`LayoutError` for a
    repeated name or a negative dimension.
    """

    def __init__(self, pieces: Sequence[tuple[str, int | Sequence[int]]]) -> None:
        shapes: dict[str, Shape] = {}
        slices: dict[str, slice] = {}
        start = 0
        for name, shape in pieces:
            dims = (int(shape),) if isinstance(shape, (int, np.integer)) else tuple(int(d) for d in shape)
            if name in shapes:
                raise LayoutError(f"layout: expected unique names, got {name!r} twice")
            if any(d < 0 for d in dims):
                raise LayoutError(f"layout piece {name!r}: expected non-negative dimensions, got {dims}")
            size = math.prod(dims)
            shapes[name], slices[name] = dims, slice(start, start + size)
            start += size
        self._shapes, self._slices, self.size = shapes, slices, start

    # --- the mapping name -> slice ------------------------------------------------------------

    def __getitem__(self, name: str) -> slice:
        return self._slices[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._slices)

    def __len__(self) -> int:
        return len(self._slices)

    def __repr__(self) -> str:
        return f"Layout({[(name, shape) for name, shape in self._shapes.items()]!r})"

    # --- facts ----------------------------------------------------------------------------------

    def shape(self, name: str) -> Shape:
        """The numpy shape of piece ``name``."""
        return self._shapes[name]

    @property
    def pieces(self) -> list[tuple[str, Shape]]:
        """``(name, shape)`` in order, as declared."""
        return list(self._shapes.items())

    def span(self, first: str, last: str) -> slice:
        """The slice from the start of piece ``first`` to the end of piece ``last`` (inclusive)."""
        start, stop = self._slices[first].start, self._slices[last].stop
        if stop < start:
            raise LayoutError(f"span: expected {first!r} before {last!r}")
        return slice(start, stop)

    # --- packing and views ----------------------------------------------------------------------

    def pack(self, values: Mapping[str, Any], out: np.ndarray | None = None) -> np.ndarray:
        """The flat float vector of ``values`` (one array-like per name, of that piece's size).

        Written into ``out`` (shape (size,)) when given, else into a new array. Raises
        :class:`LayoutError` for a missing or unknown name or a piece of the wrong size.
        """
        missing = [name for name in self._slices if name not in values]
        extra = [name for name in values if name not in self._slices]
        if missing or extra:
            raise LayoutError(f"pack: expected the pieces {list(self._slices)}, missing {missing}, unknown {extra}")
        if out is None:
            out = np.empty(self.size)
        elif out.shape != (self.size,):
            raise LayoutError(f"pack: expected out of shape ({self.size},), got {out.shape}")
        for name, sl in self._slices.items():
            flat = np.asarray(values[name], dtype=float).reshape(-1)
            if flat.size != sl.stop - sl.start:
                raise LayoutError(f"pack: piece {name!r} expected {sl.stop - sl.start} values "
                                  f"(shape {self._shapes[name]}), got {flat.size}")
            out[sl] = flat
        return out

    def parts(self, vector: Any) -> dict[str, Any]:
        """``{name: vector[slice]}``: the flat pieces of any sliceable vector (numpy or casadi)."""
        return {name: vector[sl] for name, sl in self._slices.items()}

    def views(self, vector: np.ndarray) -> dict[str, np.ndarray]:
        """``{name: view}``: each piece of the numpy ``vector`` (shape (size,)) as a view of its shape."""
        if vector.shape != (self.size,):
            raise LayoutError(f"views: expected a vector of shape ({self.size},), got {vector.shape}")
        return {name: vector[sl].reshape(self._shapes[name]) for name, sl in self._slices.items()}

    def view(self, vector: np.ndarray, name: str) -> np.ndarray:
        """Piece ``name`` of the numpy ``vector`` as a view of its shape."""
        return vector[self._slices[name]].reshape(self._shapes[name])
