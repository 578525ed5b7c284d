"""tools/unfuse.py: a trainable checkpoint recovered from a fused ONNX export computes what the export does."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))

from export_onnx import export_model, load_checkpoint  # noqa: E402
from rbyolo import ModelSpec, OBBModel, RepConv  # noqa: E402
from unfuse import _calibration_batches, fused_from_onnx, main, unfuse  # noqa: E402

try:  # tests/ may or may not be a package
    from tests.fixtures.rbyolo_fixtures import trained_like
except ImportError:
    from fixtures.rbyolo_fixtures import trained_like  # type: ignore[no-redef]

torch.set_num_threads(1)

SPEC = ModelSpec(block="rep", width=0.125, depth=0.33, head_ch=32)


def _trained_like(spec: ModelSpec = SPEC) -> OBBModel:
    return trained_like(spec).eval()


def _export(tmp_path: Path, imgsz: tuple[int, int] = (64, 96), fuse: bool = True) -> tuple[OBBModel, Path]:
    m = _trained_like()
    ref = _trained_like()
    path = export_model(m, tmp_path / "m.onnx", imgsz, fuse=fuse)
    return ref, path


def test_the_onnx_weights_load_into_the_fused_graph(tmp_path: Path) -> None:
    ref, path = _export(tmp_path)
    f = fused_from_onnx(path)
    assert f.is_fused and f.spec == SPEC
    x = torch.rand(2, 3, 64, 96)
    with torch.no_grad():
        assert torch.allclose(f(x), ref(x), atol=1e-4, rtol=1e-5)


def test_the_unfused_model_computes_the_export_and_fuses_back_to_it(tmp_path: Path) -> None:
    ref, path = _export(tmp_path)
    calib = torch.rand(8, 3, 64, 96)
    m = unfuse(fused_from_onnx(path), calib)
    assert not m.is_fused
    x = torch.rand(2, 3, 64, 96)  # not the calibration images: eval mode is exact for any input
    with torch.no_grad():
        want = ref(x)
        assert torch.allclose(m.eval()(x), want, atol=1e-4, rtol=1e-5)
        again = OBBModel(SPEC)
        again.load_state_dict(m.state_dict())
        assert torch.allclose(again.eval().fuse()(x), want, atol=1e-4, rtol=1e-5)


def test_in_training_mode_on_its_calibration_batch_it_is_the_identity_and_every_branch_learns(tmp_path: Path) -> None:
    _, path = _export(tmp_path)
    calib = torch.rand(4, 3, 64, 96)
    m = unfuse(fused_from_onnx(path), calib)
    with torch.no_grad():
        ev = m.eval().head.raw(m.features(calib))
    tr = m.train()(calib)  # batch statistics == the calibrated running statistics
    for k in ("box", "cls", "angle"):
        assert torch.allclose(tr[k], ev[k], atol=2e-3, rtol=1e-3), (k, float((tr[k] - ev[k]).abs().max()))
    tr["cls"].sum().backward()
    reps = [mod for mod in m.modules() if isinstance(mod, RepConv)]
    assert reps
    for r in reps:  # the zero-gamma branches add nothing yet, but their gammas get a gradient
        assert float(r.bn1.weight.detach().abs().sum()) == 0.0
        assert r.bn1.weight.grad is not None and float(r.bn1.weight.grad.abs().sum()) > 0.0
        if r.bn0 is not None:
            assert r.bn0.weight.grad is not None and float(r.bn0.weight.grad.abs().sum()) > 0.0


def test_it_refuses_an_unfused_export_and_a_foreign_onnx(tmp_path: Path) -> None:
    import onnx
    from onnx import TensorProto, helper

    _, path = _export(tmp_path, fuse=False)
    with pytest.raises(ValueError, match="not a fused export"):
        fused_from_onnx(path)
    g = helper.make_graph(
        [helper.make_node("Identity", ["images"], ["output0"])],
        "g",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, 8, 8])],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, [1, 3, 8, 8])],
    )
    foreign = tmp_path / "foreign.onnx"
    onnx.save(helper.make_model(g), str(foreign))
    with pytest.raises(ValueError, match="no 'spec' metadata"):
        fused_from_onnx(foreign)
    with pytest.raises(SystemExit, match="no 'spec' metadata"):
        main(["--onnx", str(foreign), "--calib", str(tmp_path), "--out", str(tmp_path / "x.pt")])
    assert not (tmp_path / "x.pt").exists()


def test_the_command_writes_a_checkpoint_the_trainer_and_exporter_load(tmp_path: Path) -> None:
    import cv2

    _, path = _export(tmp_path, imgsz=(384, 640))
    data = tmp_path / "data"
    (data / "images").mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(data / "images" / f"{i:06d}.png"), rng.integers(0, 255, (480, 848, 3), dtype=np.uint8))
    out = tmp_path / "init.pt"
    assert main(["--onnx", str(path), "--calib", str(data), "--n", "3", "--crops", "4", "--out", str(out)]) == 0
    m, ck = load_checkpoint(out)
    assert m.spec == SPEC and not m.is_fused
    assert ck["info"]["unfused_from"] == str(path)
    x = torch.rand(1, 3, 384, 640)
    with torch.no_grad():
        assert torch.allclose(m(x), _trained_like()(x), atol=1e-4, rtol=1e-5)
    # what is saved is exactly the calibrated model: the command's checks must not change it (a training-mode
    # forward would move BN's running statistics)
    crops, _ = _calibration_batches(data, 3, 4, 384, 0)
    want = unfuse(fused_from_onnx(path), crops, 0).state_dict()
    got = m.state_dict()
    assert want.keys() == got.keys()
    assert all(torch.equal(want[k], got[k]) for k in want), [k for k in want if not torch.equal(want[k], got[k])][:3]


def test_the_command_says_which_directory_has_no_images(tmp_path: Path) -> None:
    _, path = _export(tmp_path, imgsz=(384, 640))
    (tmp_path / "empty" / "images").mkdir(parents=True)
    with pytest.raises(SystemExit, match=r"empty/images: no \.png images"):
        main(["--onnx", str(path), "--calib", str(tmp_path / "empty"), "--out", str(tmp_path / "x.pt")])


def test_a_model_with_a_wider_stem_comes_back_from_its_export(tmp_path: Path) -> None:
    spec = ModelSpec(block="rep", width=0.125, depth=0.33, head_ch=32, stem_ch=16)
    m = trained_like(spec).eval()
    path = export_model(m, tmp_path / "stem.onnx", (64, 96), fuse=True)
    f = fused_from_onnx(path)
    assert f.spec == spec and f.b0.conv.out_channels == 16
    x = torch.rand(2, 3, 64, 96)
    with torch.no_grad():
        assert torch.allclose(f(x), m(x), atol=1e-4, rtol=1e-5)
