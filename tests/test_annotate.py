"""Foxglove image annotations are drawn on the pixels the boxes cover."""

from __future__ import annotations

import pytest

from companion.annotate import box_loop
from companion.domain import OrientedBox


def test_a_box_outline_runs_along_the_edges_of_the_pixels_it_covers() -> None:
    """Foxglove's image origin is the top-left corner of the top-left pixel; OrientedBox puts its centre at 0."""
    loop = box_loop(OrientedBox.from_sides(4.5, 2.0, 10.0, 1.0, 0.0), 0, (1.0, 0.0, 0.0, 1.0))
    xs = sorted({round(p["x"], 6) for p in loop["points"]})
    ys = sorted({round(p["y"], 6) for p in loop["points"]})
    assert xs == pytest.approx([0.0, 10.0]) and ys == pytest.approx([2.0, 3.0])
