"""Label files in the ultralytics OBB format: continuous image coordinates, OrientedBox's pixel centres."""

from __future__ import annotations

import pytest

from companion.dataset import box_to_label_line, label_line_to_box
from companion.domain import OrientedBox


def test_a_box_over_whole_pixels_is_written_on_the_pixel_edges() -> None:
    """Columns 0..9 and row 2 of a 100x50 image: OrientedBox centre (4.5, 2), the label spans x 0..10 and
    y 2..3 in continuous coordinates (what ultralytics and the labelling tools write), normalised."""
    box = OrientedBox.from_sides(4.5, 2.0, 10.0, 1.0, 0.0)
    fields = box_to_label_line(box, 100, 50).split()
    xs = sorted({float(v) for v in fields[1::2]})
    ys = sorted({float(v) for v in fields[2::2]})
    assert fields[0] == "0" and xs == pytest.approx([0.0, 0.1]) and ys == pytest.approx([2 / 50, 3 / 50])
    cls, back = label_line_to_box(" ".join(fields), 100, 50)
    assert cls == 0
    assert (back.cx_px, back.cy_px, back.length_px, back.width_px) == pytest.approx((4.5, 2.0, 10.0, 1.0),
                                                                                     abs=1e-4)
    assert back.angle_rad == pytest.approx(0.0, abs=1e-6)


def test_a_label_made_by_a_labelling_tool_reads_back_in_pixel_centres() -> None:
    """A rectangle drawn from the image's top-left corner to (20, 8) in a 200x100 image covers pixels 0..19."""
    cls, box = label_line_to_box("3 0 0 0.1 0 0.1 0.08 0 0.08", 200, 100)
    assert cls == 3
    assert (box.cx_px, box.cy_px, box.length_px, box.width_px) == pytest.approx((9.5, 3.5, 20.0, 8.0), abs=1e-4)
