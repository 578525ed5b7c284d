"""Synthetic detector data set on the synthetic D455 renderer, in the ultralytics OBB layout.

``generate_dataset(out_dir, n, seed)`` writes, for frame ``i`` of ``n``:

- ``images/<name>.png``: the colour image (BGR PNG, the renderer's 848x480 by default);
- ``labels/<name>.txt``: one line per visible sleeve, ``class x1 y1 x2 y2 x3 y3 x4 y4`` with the corners
  normalised by the image width/height (ultralytics OBB text format, continuous coordinates: the image
  spans 0..1; empty file = no sleeve);
- ``depth/<name>.png``: aligned depth, 16-bit PNG, millimetres (0 = no data);
- ``meta/<name>.json``: the camera pose, the sleeve's distance and size, the image effects (for analysis).

Every frame is drawn from its own generator seeded with ``(seed, i)``, so a set can be built in parallel
shards (``start``) and two sets with different ``seed`` never share a frame. Scenes come from
``random_scene``; camera poses put the sleeve at a depth of ``distance_m`` (default 1-8 m) anywhere in or near
the image (some frames partly clipped), with any body yaw and a camera tilt up to ``max_tilt_deg``; a share of
the frames have no sleeve at all (sleeve-free scenes or the camera looking past it), and fog, noise, blur and
exposure vary per frame.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from companion.domain import PIXEL_CENTRE, OrientedBox
from companion.errors import CompanionError
from companion.geometry import R_BODY_CAM_DOWN, quat_from_euler, quat_to_matrix
from companion.outputs import replace_atomic
from companion.sim.render import (
    RENDERER_VERSION,
    ImageEffects,
    Renderer,
    RenderResult,
    d455_intrinsics,
    random_scene,
)

__all__ = [
    "MANIFEST",
    "DatasetOptions",
    "LabelledFrame",
    "box_to_label_line",
    "check_set_directory",
    "generate_dataset",
    "iter_frames",
    "label_line_to_box",
    "read_labels",
    "sample_frame",
]


@dataclass(frozen=True)
class DatasetOptions:
    width_px: int = 848
    height_px: int = 480
    distance_m: tuple[float, float] = (1.0, 8.0)
    max_tilt_deg: float = 30.0
    no_sleeve_scene_frac: float = 0.08
    look_away_frac: float = 0.07
    out_of_frame_margin: float = 0.08  # sleeve centres up to this fraction outside the image
    min_mask_px: int = 10  # a sleeve gets a label only with this many visible pixels ...
    min_length_px: float = 6.0  # ... and a visible length of at least this ...
    min_visible_fraction: float = 0.2  # ... and this share of its silhouette in view
    frames_per_scene: int = 5  # camera poses per random scene (building a scene's texture costs ~0.1 s)


@dataclass(frozen=True, eq=False)
class LabelledFrame:
    name: str
    result: RenderResult
    boxes: tuple[OrientedBox, ...]
    meta: dict[str, object]


def box_to_label_line(box: OrientedBox, width_px: int, height_px: int, cls: int = 0) -> str:
    """One ultralytics OBB label line for ``box``.

    Label files use ultralytics' (and the labelling tools') continuous image coordinates: the image spans
    [0, 1], the centre of pixel i is at (i + 0.5) / W. ``OrientedBox`` puts it at i, so the corners move by
    half a pixel on the way out (and back in ``label_line_to_box``)."""
    c = box.corners_px()
    vals = []
    for x, y in c:
        vals += [f"{(x + PIXEL_CENTRE) / width_px:.6f}", f"{(y + PIXEL_CENTRE) / height_px:.6f}"]
    return f"{cls} " + " ".join(vals)


def label_line_to_box(line: str, width_px: int, height_px: int) -> tuple[int, OrientedBox]:
    """Parse one ultralytics OBB label line back into (class, OrientedBox) in pixels.

    ValueError (saying what is wrong) for a line that is not ``class x1 y1 ... x4 y4`` with a non-negative
    integer class and finite normalised corners spanning a non-empty box, within half an image of it (the
    rotated rectangle of a sleeve cut by the image edge may reach past the edge)."""
    parts = line.split()
    if len(parts) != 9:
        raise ValueError(f"expected 9 fields (class + 4 corners), got {len(parts)}: {line.strip()!r}")
    try:
        cls_f = float(parts[0])
        coords = [float(v) for v in parts[1:]]
    except ValueError:
        raise ValueError(f"not numbers: {line.strip()!r}") from None
    if not (math.isfinite(cls_f) and cls_f >= 0 and cls_f == int(cls_f)):
        raise ValueError(f"class must be a non-negative integer, got {parts[0]!r}")
    if not all(math.isfinite(v) and -0.5 <= v <= 1.5 for v in coords):
        raise ValueError(f"corners must be normalised image coordinates (0..1): {line.strip()!r}")
    pts = np.array(coords, np.float64).reshape(4, 2)
    pts[:, 0] = pts[:, 0] * width_px - PIXEL_CENTRE
    pts[:, 1] = pts[:, 1] * height_px - PIXEL_CENTRE
    pts = pts.astype(np.float32)
    (cx, cy), (w, h), a = cv2.minAreaRect(pts)
    if not (w > 0.0 and h > 0.0):
        raise ValueError(f"the four corners span no area: {line.strip()!r}")
    return int(cls_f), OrientedBox.from_min_area_rect(((float(cx), float(cy)), (float(w), float(h)), float(a)))


def read_labels(path: Path, width_px: int, height_px: int) -> list[tuple[int, OrientedBox]]:
    """The labels of one image; none when the file does not exist. ValueError names the bad line."""
    if not path.exists():
        return []
    if not path.is_file():
        raise ValueError("not a file")
    out = []
    for k, line in enumerate(path.read_text().splitlines(), start=1):
        if line.strip():
            try:
                out.append(label_line_to_box(line, width_px, height_px))
            except ValueError as err:
                raise ValueError(f"line {k}: {err}") from None
    return out


def _pose(
    rng: np.random.Generator,
    p_target: npt.NDArray[np.float64],
    opts: DatasetOptions,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    look_away: bool,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], dict[str, float]]:
    yaw = float(rng.uniform(-math.pi, math.pi))
    tilt = math.radians(float(rng.uniform(0.0, opts.max_tilt_deg)))
    tdir = float(rng.uniform(-math.pi, math.pi))
    roll, pitch = tilt * math.cos(tdir), tilt * math.sin(tdir)
    R_ned_body = quat_to_matrix(quat_from_euler(roll, pitch, yaw))
    R_ned_cam = R_ned_body @ R_BODY_CAM_DOWN
    w, h = opts.width_px, opts.height_px
    m = opts.out_of_frame_margin
    if look_away:  # the sleeve's centre lands well outside the image
        side = int(rng.integers(0, 4))
        u = float(rng.uniform(-0.9, -0.45)) * w if side == 0 else float(rng.uniform(1.45, 1.9)) * w
        v = float(rng.uniform(0, h))
        if side >= 2:
            u = float(rng.uniform(0, w))
            v = float(rng.uniform(-0.9, -0.45)) * h if side == 2 else float(rng.uniform(1.45, 1.9)) * h
    else:
        u = float(rng.uniform(-m, 1 + m)) * w
        v = float(rng.uniform(-m, 1 + m)) * h
    z = float(rng.uniform(*opts.distance_m))
    d_cam = np.array([(u - cx) / fx, (v - cy) / fy, 1.0])
    p_cam = p_target - R_ned_cam @ (d_cam * z)
    info = {"yaw_rad": yaw, "roll_rad": roll, "pitch_rad": pitch, "distance_m": z, "u_px": u, "v_px": v}
    return R_ned_cam, p_cam, info


def _scene(seed: int, scene_index: int, opts: DatasetOptions) -> Renderer:
    rng = np.random.default_rng([int(seed), int(scene_index), 0x5CE4E])
    with_sleeve = rng.random() >= opts.no_sleeve_scene_frac
    scene = random_scene(rng, with_sleeve=with_sleeve)
    K = d455_intrinsics(opts.width_px, opts.height_px)
    return Renderer(scene, intrinsics=K, seed=int(rng.integers(0, 2**31 - 1)))


def sample_frame(
    seed: int, index: int, opts: DatasetOptions | None = None, renderer: Renderer | None = None
) -> LabelledFrame:
    """Render frame ``index`` of the set ``seed`` (deterministic; ``renderer`` is a cache of its scene)."""
    opts = opts or DatasetOptions()
    scene_index = index // opts.frames_per_scene
    if renderer is None:
        renderer = _scene(seed, scene_index, opts)
    scene, K = renderer.scene, renderer.K
    rng = np.random.default_rng([int(seed), int(index)])
    effects = ImageEffects(
        exposure_gain=float(np.exp(rng.uniform(math.log(0.6), math.log(1.5)))),
        blur_sigma_px=float(rng.choice([0.0, 0.0, rng.uniform(0.3, 1.5)])),
        color_noise_sigma=float(rng.uniform(1.0, 7.0)),
    )
    if scene.sleeves:
        p_target = np.asarray(scene.sleeves[0].p_ned_m, dtype=np.float64)
    else:
        p_target = np.asarray(scene.conductors[0].p_ned_m, dtype=np.float64)
    look_away = bool(rng.random() < opts.look_away_frac)
    R_ned_cam, p_cam, info = _pose(rng, p_target, opts, K.fx_px, K.fy_px, K.cx_px, K.cy_px, look_away)
    res = renderer.render(R_ned_cam, p_cam, t_ns=0, seq=int(index), effects=effects)
    boxes = []
    labelled = []
    for t in res.truth:
        ok = (
            t.box is not None
            and t.mask_px >= opts.min_mask_px
            and t.box.length_px >= opts.min_length_px
            and t.visible_fraction >= opts.min_visible_fraction
        )
        labelled.append(ok)
        if ok and t.box is not None:
            boxes.append(t.box)
    meta: dict[str, object] = {
        "seed": int(seed),
        "index": int(index),
        "scene_index": int(scene_index),
        "with_sleeve": bool(scene.sleeves),
        "look_away": look_away,
        "ground": scene.ground,
        "fog_visibility_m": scene.fog_visibility_m if math.isfinite(scene.fog_visibility_m) else None,
        "exposure_gain": effects.exposure_gain,
        "blur_sigma_px": effects.blur_sigma_px,
        "color_noise_sigma": effects.color_noise_sigma,
        "psf_sigma_px": effects.psf_sigma_px,
        **info,
        "sleeves": [
            {
                "mask_px": t.mask_px,
                "visible_fraction": t.visible_fraction,
                "length_m": t.length_m,
                "diameter_m": t.diameter_m,
                "labelled": ok,
                "box": None
                if t.box is None
                else [t.box.cx_px, t.box.cy_px, t.box.length_px, t.box.width_px, t.box.angle_rad],
            }
            for t, ok in zip(res.truth, labelled, strict=True)
        ],
        "p_ned_cam_m": [float(v) for v in p_cam],
    }
    return LabelledFrame(f"s{seed}_{index:06d}", res, tuple(boxes), meta)


def iter_frames(
    seed: int, n: int, start: int = 0, opts: DatasetOptions | None = None
) -> Iterator[LabelledFrame]:
    opts = opts or DatasetOptions()
    cache: tuple[int, Renderer] | None = None
    for i in range(start, start + n):
        si = i // opts.frames_per_scene
        if cache is None or cache[0] != si:
            cache = (si, _scene(seed, si, opts))
        yield sample_frame(seed, i, opts, cache[1])


def _imwrite(path: Path, img: np.ndarray, params: list[int]) -> None:
    """The image encoded as ``path``'s suffix says, written whole (``replace_atomic``: a partial file renamed
    over ``path``, so a reader never sees a truncated image); a failure (disk full, read-only) is an error
    naming the file, not a missing image, and leaves no partial file."""
    ok, buf = cv2.imencode(path.suffix, img, params)
    try:
        if not ok:
            raise CompanionError(f"{path}: cannot encode")
        replace_atomic(path, lambda tmp: tmp.write_bytes(buf.tobytes()))
    except CompanionError as err:
        raise CompanionError(f"{path}: cannot write the image (disk full or not writable?)") from err


def _write_text(path: Path, text: str) -> None:
    replace_atomic(path, lambda tmp: tmp.write_text(text))  # whole, or an error naming ``path``


MANIFEST = "dataset.json"  # what a set directory holds: its seed and options, so shards stay one set


def _manifest(seed: int, opts: DatasetOptions, write_depth: bool) -> dict[str, object]:
    d = dataclasses.asdict(opts)
    d["distance_m"] = list(opts.distance_m)
    return {"seed": int(seed), "depth": bool(write_depth), "options": d, "renderer": RENDERER_VERSION}


def check_set_directory(out_dir: str | Path, seed: int, opts: DatasetOptions | None = None,
                        write_depth: bool = True) -> None:
    """``out_dir`` is empty, or holds frames of this same set (seed, options, depth or not): shards written
    with ``--start`` go into one directory; frames of another set there would make a mixed set that
    ``eval detector`` and training take as one. A ``CompanionError`` names the file and what differs."""
    opts = opts or DatasetOptions()
    out = Path(out_dir)
    want = _manifest(seed, opts, write_depth)
    mf = out / MANIFEST
    if mf.is_file():
        try:
            have = json.loads(mf.read_text())
        except (OSError, UnicodeDecodeError, ValueError) as err:
            raise CompanionError(f"{mf}: unreadable set manifest ({type(err).__name__})") from None
        if not isinstance(have, dict):
            raise CompanionError(f"{mf}: unreadable set manifest (not a JSON object)")
        for key in ("seed", "depth", "options", "renderer"):
            if have.get(key) != want[key]:
                raise CompanionError(f"{out}: holds frames of another set ({MANIFEST}: {key} {have.get(key)!r}, "
                                     f"this run: {want[key]!r}); give another --out")
        return
    images = out / "images"
    if images.is_dir():  # a set written before the manifest existed: its image names carry the seed
        prefix = f"s{int(seed)}_"
        other = next((f.name for f in sorted(images.iterdir()) if not f.name.startswith(prefix)), None)
        if other is not None:
            raise CompanionError(f"{out}: holds frames of another set ({images / other}; this run writes "
                                 f"{prefix}*); give another --out")


def generate_dataset(
    out_dir: str | Path,
    n: int,
    seed: int,
    start: int = 0,
    opts: DatasetOptions | None = None,
    write_depth: bool = True,
    png_compression: int = 1,
) -> Path:
    """Write frames ``start .. start + n - 1`` of set ``seed`` under ``out_dir``; returns ``out_dir``."""
    opts = opts or DatasetOptions()
    out = Path(out_dir)
    check_set_directory(out, seed, opts, write_depth)
    dirs = {k: out / k for k in ("images", "labels", "depth", "meta")}
    for k, d in dirs.items():
        if k != "depth" or write_depth:
            d.mkdir(parents=True, exist_ok=True)
    mf = out / MANIFEST
    if not mf.is_file():
        tmp = out / f"{MANIFEST}.{os.getpid()}.tmp"  # shards written side by side write the same manifest
        tmp.write_text(json.dumps(_manifest(seed, opts, write_depth), indent=1) + "\n")
        tmp.replace(mf)
    params = [cv2.IMWRITE_PNG_COMPRESSION, int(png_compression)]
    for fr in iter_frames(seed, n, start, opts):
        f = fr.result.frame
        # every file whole (``replace_atomic``: a partial name, then renamed), and the image, which makes the frame
        # part of the set, last: a run stopped midway (Ctrl-C, disk full) never leaves an image without its
        # label, which training and evaluation would read as a frame without a sleeve
        lines = [box_to_label_line(b, f.intrinsics.width_px, f.intrinsics.height_px) for b in fr.boxes]
        _write_text(dirs["labels"] / f"{fr.name}.txt", "".join(line + "\n" for line in lines))
        if write_depth:
            mm = np.clip(np.round(f.depth_m * 1000.0), 0, 65535).astype(np.uint16)
            _imwrite(dirs["depth"] / f"{fr.name}.png", mm, params)
        _write_text(dirs["meta"] / f"{fr.name}.json", json.dumps(fr.meta))
        _imwrite(dirs["images"] / f"{fr.name}.png", f.color_bgr, params)
    return out
