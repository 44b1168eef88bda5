"""Checks that a saved plot holds a plot: its PNG's pixel size, its number of axes, and that no
plot area is blank. File sizes say nothing of that (an empty figure is still a large PNG).

Use the ``saved_figures`` fixture (tests/conftest.py): it records every
``matplotlib.figure.Figure.savefig`` of the test (pyplot figures included), so the figure behind a
PNG can be checked without the plotting code returning it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np

#: Pixels left out at each side of an axes' area: its spines and the tick marks on them.
_INSET_PX = 4


def check_png(path: Path, *, width_px: int, height_px: int) -> np.ndarray:
    """Assert that ``path`` is a PNG of about that pixel size (±1 px) that is not one colour; its pixels."""
    from matplotlib.image import imread

    img = imread(Path(path))
    assert img.ndim == 3 and abs(img.shape[1] - width_px) <= 1 and abs(img.shape[0] - height_px) <= 1, \
        f"{Path(path).name}: {img.shape[1]}x{img.shape[0]} px, expected {width_px}x{height_px}"
    assert len(np.unique(img.reshape(-1, img.shape[2]), axis=0)) > 1, f"{Path(path).name} is one colour"
    return img


class SavedFigures:
    """The figures saved during a test, by the resolved path they were saved to."""

    def __init__(self) -> None:
        self.by_path: dict[Path, tuple[Any, float]] = {}

    def wrap(self, savefig: Callable[..., Any]) -> Callable[..., Any]:
        record = self.by_path

        def recording_savefig(fig: Any, fname: Any, *args: Any, **kwargs: Any) -> Any:
            out = savefig(fig, fname, *args, **kwargs)
            if isinstance(fname, (str, Path)):
                record[Path(fname).resolve()] = (fig, float(kwargs.get("dpi") or fig.dpi))
            return out

        return recording_savefig

    def figure(self, path: Path) -> Any:
        """The figure saved to ``path`` in this test (to look at what it draws)."""
        assert Path(path).resolve() in self.by_path, f"{path} was not saved through Figure.savefig in this test"
        return self.by_path[Path(path).resolve()][0]

    def check(self, path: Path, *, axes: int) -> None:
        """Assert that ``path`` is a PNG of the recorded figure's pixel size, that the figure has
        ``axes`` axes, and that each axes' area holds more than one colour (something drawn)."""
        path = Path(path)
        assert path.resolve() in self.by_path, f"{path} was not saved through Figure.savefig in this test"
        fig, dpi = self.by_path[path.resolve()]
        width_px, height_px = np.round(np.asarray(fig.get_size_inches()) * dpi).astype(int)
        img = check_png(path, width_px=int(width_px), height_px=int(height_px))
        assert len(fig.axes) == axes, f"{path.name}: {len(fig.axes)} axes, expected {axes}"
        h, w = img.shape[:2]
        for i, ax in enumerate(fig.axes):
            box = ax.get_position()  # figure fraction, as laid out when saved
            top, bottom = round(h * (1 - box.y1)) + _INSET_PX, round(h * (1 - box.y0)) - _INSET_PX
            left, right = round(w * box.x0) + _INSET_PX, round(w * box.x1) - _INSET_PX
            area = img[top:bottom, left:right].reshape(-1, img.shape[2])
            assert area.size and len(np.unique(area, axis=0)) > 1, \
                f"{path.name}: axes {i} ({ax.get_title()!r}) has a blank plot area"


def legends_clear_of_data(fig: Any) -> list[Any]:
    """Assert that no legend of ``fig`` (its own or an axes') covers a plot area; the legends.

    Uses the layout of the last draw (the saved PNG's), in the figure's own display units."""
    legends = list(fig.legends) + [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None]
    for legend in legends:
        box = legend.get_window_extent()
        for i, ax in enumerate(fig.axes):
            assert not box.overlaps(ax.get_window_extent()), \
                f"a legend covers the plot area of axes {i} ({ax.get_title()!r})"
    return legends


def legend_labels(fig: Any) -> set[str]:
    """Every entry of every legend of ``fig``."""
    legends = list(fig.legends) + [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None]
    return {t.get_text() for legend in legends for t in legend.get_texts()}


def horizontal_lines(ax: Any) -> list[float]:
    """The y values of the horizontal lines (axhline and constant lines) drawn in ``ax``."""
    out = []
    for line in ax.get_lines():
        y = np.asarray(line.get_ydata(), dtype=float)
        if y.size and np.all(y == y[0]):
            out.append(float(y[0]))
    return out
