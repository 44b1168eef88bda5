"""Layout: slices from names and shapes, packing by name, views, and the errors it raises."""

from __future__ import annotations

import numpy as np
import pytest

from plant_models.layout import Layout, LayoutError


def test_slices_pack_and_views_follow_the_declaration():
    layout = Layout([("a", (2, 3)), ("s", 2), ("w", (1,))])
    assert layout.size == 9 and list(layout) == ["a", "s", "w"]
    assert layout["a"] == slice(0, 6) and layout["s"] == slice(6, 8) and layout.span("s", "w") == slice(6, 9)
    vec = layout.pack({"w": 7.0, "s": [5, 6], "a": np.arange(6).reshape(2, 3)})  # by name, any order
    assert np.array_equal(vec, [0, 1, 2, 3, 4, 5, 5, 6, 7])
    views = layout.views(vec)
    assert views["a"].shape == (2, 3) and views["a"][1, 2] == 5 and np.shares_memory(views["a"], vec)
    assert np.array_equal(layout.view(vec, "s"), [5, 6])


@pytest.mark.parametrize("values, match", [
    ({"a": np.zeros(6), "s": [1, 2]}, "missing"),
    ({"a": np.zeros(6), "s": [1, 2], "w": 1, "x": 0}, "unknown"),
    ({"a": np.zeros(5), "s": [1, 2], "w": 1}, "'a' expected 6"),
])
def test_pack_rejects_missing_unknown_and_missized_pieces(values, match):
    with pytest.raises(LayoutError, match=match):
        Layout([("a", (2, 3)), ("s", 2), ("w", 1)]).pack(values)


def test_a_repeated_name_is_an_error():
    with pytest.raises(LayoutError, match="unique"):
        Layout([("a", 1), ("a", 2)])
