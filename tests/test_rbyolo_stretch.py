"""The input contrast stretch (``rbyolo.ContrastStretch``): what it changes, what it leaves alone, that the
training crops see what the deployed model computes, and that it exports to ONNX like the rest."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))

import train_detector  # noqa: E402
from export_onnx import export_model  # noqa: E402
from rbyolo import ContrastStretch, ModelSpec, OBBModel  # noqa: E402

from companion.infer.decode import letterbox  # noqa: E402

REF = 0.05


def _image(std: float, seed: int = 0, h: int = 96, w: int = 160) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    base = np.array([0.55, 0.6, 0.5], np.float32).reshape(1, 3, 1, 1)
    x = base + rng.standard_normal((1, 3, h, w)).astype(np.float32) * std
    return torch.from_numpy(x)


def _region_std(x: torch.Tensor) -> float:
    rows, cols = ContrastStretch.region(int(x.shape[2]), int(x.shape[3]))
    c = x[:, :, rows, cols]
    return float((c - c.mean((2, 3), keepdim=True)).pow(2).mean().sqrt())


def test_an_image_with_enough_contrast_passes_unchanged() -> None:
    st = ContrastStretch(REF, 6.0)
    x = _image(0.08)
    assert _region_std(x) > REF
    assert torch.equal(st(x), x)


def test_a_low_contrast_image_is_stretched_to_the_reference_around_its_own_mean() -> None:
    st = ContrastStretch(REF, 6.0)
    x = _image(0.02)
    y = st(x)
    assert _region_std(y) == pytest.approx(REF, rel=1e-4)
    rows, cols = st.region(int(x.shape[2]), int(x.shape[3]))
    mu_x = x[:, :, rows, cols].mean((2, 3))
    mu_y = y[:, :, rows, cols].mean((2, 3))
    assert torch.allclose(mu_x, mu_y, atol=1e-6)  # the mean (and so the colour cast) stays
    mu = mu_x.reshape(1, 3, 1, 1)
    gain = REF / _region_std(x)  # one gain for every pixel and channel: colours keep their direction
    assert torch.allclose(y - mu, (x - mu) * gain, atol=1e-5)


def test_the_gain_is_capped_and_a_flat_image_stays_flat() -> None:
    st = ContrastStretch(REF, 6.0)
    x = _image(0.001)
    _, gain = st.stats(x)
    assert float(gain) == 6.0
    flat = torch.full((1, 3, 64, 64), 0.7)
    y = st(flat)
    assert torch.isfinite(y).all() and torch.allclose(y, flat)


def test_letterbox_padding_is_outside_the_statistics() -> None:
    st = ContrastStretch(REF, 6.0)
    rng = np.random.default_rng(3)
    img = (128 + rng.standard_normal((480, 848, 3)) * 4).clip(0, 255).astype(np.uint8)
    lb, params = letterbox(img, 640, 384)
    pad = round(params.pad_y)
    assert pad > 0
    x = torch.from_numpy(np.ascontiguousarray(lb[:, :, ::-1])).permute(2, 0, 1)[None].float() / 255
    x2 = x.clone()
    x2[:, :, :pad] = 0.0
    x2[:, :, 384 - pad :] = 1.0
    for a, b in zip(st.stats(x), st.stats(x2), strict=True):
        assert torch.equal(a, b)
    rows, _ = st.region(384, 640)
    assert rows.start >= pad and rows.stop <= 384 - pad


def test_a_training_crop_is_what_the_deployed_model_computes_from_the_whole_image() -> None:
    st = ContrastStretch(REF, 6.0)
    rng = np.random.default_rng(5)
    img = (150 + rng.standard_normal((384, 640, 3)) * 5).clip(0, 255).astype(np.uint8)  # foggy: std ~0.02
    full = torch.from_numpy(np.ascontiguousarray(img[:, :, ::-1])).permute(2, 0, 1)[None].float() / 255
    con, gain, tint = torch.tensor(1.1).reshape(1, 1, 1), torch.tensor(0.9).reshape(1, 1, 1), torch.tensor(
        [0.95, 1.0, 1.05]
    ).reshape(3, 1, 1)
    mean = float(img.mean()) / 255
    deployed = st(train_detector.jitter(full, mean, con, gain, tint))  # the whole jittered image, stretched
    assert float(st.stats(train_detector.jitter(full, mean, con, gain, tint))[1]) > 1.5
    whole = train_detector.stretched_crop(full, img, con, gain, tint, st)
    assert torch.allclose(whole, deployed, atol=1e-6)
    crop = train_detector.stretched_crop(full[:, :, 40:168, 300:428], img, con, gain, tint, st)
    assert torch.allclose(crop, deployed[:, :, 40:168, 300:428], atol=1e-6)


def test_sample_batch_stretches_low_contrast_images_and_keeps_the_labels() -> None:
    rng = np.random.default_rng(1)
    img = (150 + rng.standard_normal((384, 640, 3)) * 4).clip(0, 255).astype(np.uint8)
    sleeve = np.array([[320.0, 192.0, 80.0, 8.0, 0.4]], np.float32)
    st = ContrastStretch(REF, 6.0)
    xa, ta = train_detector.sample_batch(np.random.default_rng(2), [img], [sleeve], 4, 128, stretch=None)
    xb, tb = train_detector.sample_batch(np.random.default_rng(2), [img], [sleeve], 4, 128, stretch=st)
    for a, b in zip(ta, tb, strict=True):
        assert torch.equal(a, b)
    sa = float((xa - xa.mean((2, 3), keepdim=True)).std())
    sb = float((xb - xb.mean((2, 3), keepdim=True)).std())
    assert sb > 1.5 * sa


def test_a_stretching_model_exports_and_onnxruntime_matches_torch(tmp_path: Path) -> None:
    import onnxruntime as ort

    torch.manual_seed(0)
    m = OBBModel(ModelSpec(block="rep", width=0.125, depth=0.33, head_ch=32, stretch_ref=REF)).eval()
    x = _image(0.01, h=128, w=192).clamp(0, 1)
    assert float(m.stretch.stats(x)[1]) > 3.0  # x is a low-contrast input: the stretch works on it
    with torch.no_grad():
        y_t = m(x).numpy()
        assert np.array_equal(y_t, m.forward_stretched(m.stretch(x)).numpy())
    path = export_model(m, tmp_path / "s.onnx", (128, 192), fuse=True)
    plain = export_model(OBBModel(replace(m.spec, stretch_ref=None)), tmp_path / "p.onnx", (128, 192))
    g = onnx.load(str(path))
    assert not [n for n in g.graph.node if n.op_type == "BatchNormalization"]
    # the stretch is in the graph (its reductions), and only there
    assert [n for n in g.graph.node if n.op_type == "ReduceMean"]
    assert not [n for n in onnx.load(str(plain)).graph.node if n.op_type == "ReduceMean"]
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    y_o = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"]).run(None, {"images": x.numpy()})[0]
    scale = np.abs(y_t).max(axis=2, keepdims=True) + 1.0
    assert (np.abs(y_o - y_t) / scale).max() < 1e-4


def test_spec_validation_and_continuing_from_a_model_without_the_stretch(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="stretch_ref"):
        ModelSpec(stretch_ref=0.0)
    with pytest.raises(ValueError, match="stretch_max"):
        ModelSpec(stretch_ref=0.05, stretch_max=0.5)
    spec = ModelSpec(block="rep", width=0.125, depth=0.33, head_ch=32)
    assert replace(spec, stretch_ref=REF) != spec
    # a checkpoint without the stretch loads into a stretching model (the stretch has no weights)
    plain = OBBModel(spec)
    stretching = OBBModel(replace(spec, stretch_ref=REF))
    stretching.load_state_dict(plain.state_dict())
    assert set(stretching.state_dict()) == set(plain.state_dict())


def test_training_refuses_a_bad_stretch_option_before_loading_any_data(tmp_path: Path) -> None:
    args = ["--data", str(tmp_path / "no-such-set"), "--out", str(tmp_path / "run"), "--stretch-ref", "-1"]
    with pytest.raises(SystemExit, match="--stretch-ref / --stretch-max: stretch_ref must be > 0"):
        train_detector.main(args)
    assert not (tmp_path / "run").exists()



def test_training_refuses_a_bad_stem_width_before_loading_any_data(tmp_path: Path) -> None:
    args = ["--data", str(tmp_path / "no-such-set"), "--out", str(tmp_path / "run"), "--stem-ch", "0"]
    with pytest.raises(SystemExit, match="--stem-ch: expected a positive number of channels, got 0"):
        train_detector.main(args)
    assert not (tmp_path / "run").exists()
