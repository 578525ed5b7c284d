"""Procedural ground textures (farmland, village, forest) for the synthetic D455. Pure numpy + OpenCV."""

from __future__ import annotations

import cv2
import numpy as np
import numpy.typing as npt

__all__ = ["GROUND_STYLES", "make_ground_texture"]

GROUND_STYLES = ("farmland", "village", "forest")
U8 = npt.NDArray[np.uint8]


def _smooth_noise(rng: np.random.Generator, size: int, cells: int) -> npt.NDArray[np.float32]:
    """Value noise in [-1, 1]: a coarse random grid upsampled with cubic interpolation."""
    coarse = rng.uniform(-1.0, 1.0, (cells, cells)).astype(np.float32)
    out = np.asarray(cv2.resize(coarse, (size, size), interpolation=cv2.INTER_CUBIC), dtype=np.float32)
    return out


def _farmland(rng: np.random.Generator, size: int) -> U8:
    img = np.zeros((size, size, 3), np.float32)
    palette = np.array([[60, 120, 80], [40, 140, 110], [70, 110, 140], [50, 90, 120], [90, 160, 170],
                        [40, 100, 60], [110, 150, 160]], np.float32)  # BGR greens, browns, straw
    n_cut = int(rng.integers(3, 7))
    xs = np.sort(rng.integers(0, size, n_cut))
    ys = np.sort(rng.integers(0, size, n_cut))
    xe = np.concatenate([[0], xs, [size]])
    ye = np.concatenate([[0], ys, [size]])
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    for i in range(len(ye) - 1):
        for j in range(len(xe) - 1):
            col = palette[rng.integers(0, len(palette))] * rng.uniform(0.8, 1.15)
            sl = (slice(ye[i], ye[i + 1]), slice(xe[j], xe[j + 1]))
            period = rng.uniform(6, 20)
            ang = rng.uniform(0, np.pi)
            rows = np.sin((xx[sl] * np.cos(ang) + yy[sl] * np.sin(ang)) * 2 * np.pi / period)
            img[sl] = col * (1.0 + 0.12 * rows[..., None])
    # dirt tracks between fields
    for x in xs:
        img[:, max(0, x - 3):x + 3] = (80, 120, 150)
    for y in ys:
        img[max(0, y - 3):y + 3, :] = (80, 120, 150)
    return img.clip(0, 255).astype(np.uint8)


def _village(rng: np.random.Generator, size: int) -> U8:
    img = np.empty((size, size, 3), np.float32)
    img[:] = (150, 170, 175)
    img *= (1.0 + 0.1 * _smooth_noise(rng, size, 16))[..., None]
    for _ in range(int(rng.integers(2, 4))):  # roads
        y = int(rng.integers(0, size))
        img[max(0, y - 20):y + 20, :] = (95, 95, 100)
        x = int(rng.integers(0, size))
        img[:, max(0, x - 20):x + 20] = (95, 95, 100)
    roofs = np.array([[50, 60, 170], [70, 80, 150], [120, 120, 120], [60, 60, 70], [140, 150, 160]], np.float32)
    for _ in range(int(rng.integers(25, 60))):
        w, h = rng.integers(60, 220, 2)
        x0, y0 = rng.integers(0, size - 1, 2)
        col = roofs[rng.integers(0, len(roofs))]
        img[y0:y0 + h, x0:x0 + w] = col
        img[y0:y0 + h, x0 + w // 2:x0 + w // 2 + 3] = col * 0.7  # ridge line
        img[y0:y0 + 3, x0:x0 + w] = 40
    return img.clip(0, 255).astype(np.uint8)


def _forest(rng: np.random.Generator, size: int) -> U8:
    img = np.empty((size, size, 3), np.float32)
    img[:] = (40, 80, 50)
    img *= (1.0 + 0.25 * _smooth_noise(rng, size, 32))[..., None]
    n = int(size * size / 900)
    cx = rng.integers(0, size, n)
    cy = rng.integers(0, size, n)
    rad = rng.integers(8, 30, n)
    shade = rng.uniform(0.6, 1.4, n)
    out = img.clip(0, 255).astype(np.uint8)
    for x, y, r, s in zip(cx, cy, rad, shade, strict=True):
        col = (int(30 * s), int(90 * s), int(45 * s))
        cv2.circle(out, (int(x), int(y)), int(r), col, -1, lineType=cv2.LINE_AA)
        cv2.circle(out, (int(x - r // 3), int(y - r // 3)), max(1, int(r // 2)),
                   (int(45 * s), int(120 * s), int(70 * s)), -1, lineType=cv2.LINE_AA)
    return out


def make_ground_texture(style: str, seed: int, size: int = 1024) -> U8:
    """A BGR texture of ``size`` x ``size`` pixels; the renderer maps it with wrap-around."""
    if style not in GROUND_STYLES:
        raise ValueError(f"unknown ground style {style!r} (expected one of {', '.join(GROUND_STYLES)})")
    rng = np.random.default_rng([seed, GROUND_STYLES.index(style)])
    img = {"farmland": _farmland, "village": _village, "forest": _forest}[style](rng, size)
    grain = rng.normal(0.0, 6.0, (size, size, 1)).astype(np.float32)
    out: U8 = (img.astype(np.float32) + grain).clip(0, 255).astype(np.uint8)
    return out
