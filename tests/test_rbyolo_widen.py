"""tools/widen.py: the widened model computes what the trained one computes, in eval and training mode."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))

from rbyolo import ModelSpec, OBBModel  # noqa: E402
from widen import main, widen  # noqa: E402

try:  # tests/ may or may not be a package
    from tests.fixtures.rbyolo_fixtures import trained_like
except ImportError:
    from fixtures.rbyolo_fixtures import trained_like  # type: ignore[no-redef]

torch.set_num_threads(1)


def _trained_like(spec: ModelSpec) -> OBBModel:
    return trained_like(spec)


SPEC = ModelSpec(block="rep", width=0.125, depth=0.33, head_ch=32)


def test_the_widened_model_gives_the_same_outputs_in_eval_mode() -> None:
    m = _trained_like(SPEC).eval()
    w = widen(m, 0.1875, 48).eval()
    assert w.spec.width == 0.1875 and w.spec.head_ch == 48
    assert sum(p.numel() for p in w.parameters()) > sum(p.numel() for p in m.parameters())
    x = torch.rand(1, 3, 96, 160)
    with torch.no_grad():
        a, b = m(x), w(x)
    assert a.shape == b.shape
    assert torch.allclose(a, b, atol=1e-4, rtol=1e-5), float((a - b).abs().max())


def test_the_widened_model_gives_the_same_training_outputs_and_its_new_channels_get_gradients() -> None:
    m = _trained_like(SPEC).train()
    w = widen(m, 0.1875, 48).train()
    _assert_same_training_outputs_and_new_stem_channels_learn(m, w)


def _assert_same_training_outputs_and_new_stem_channels_learn(m: OBBModel, w: OBBModel) -> None:
    x = torch.rand(2, 3, 64, 96)
    ra, rb = m(x), w(x)
    for k in ("box", "cls", "angle"):
        assert torch.allclose(ra[k], rb[k], atol=1e-4, rtol=1e-5), k
    rb["cls"].sum().backward()
    g = w.b0.conv.weight.grad
    assert g is not None
    assert float(g[8:].abs().sum()) > 0.0  # the stem channels that did not exist before learn


def test_the_fused_widened_model_matches_too() -> None:
    m = _trained_like(SPEC).eval()
    w = widen(m, 0.25, 64).eval().fuse()
    x = torch.rand(1, 3, 64, 128)
    with torch.no_grad():
        assert torch.allclose(m(x), w(x), atol=1e-4, rtol=1e-5)


def test_widen_refuses_what_it_cannot_preserve() -> None:
    with pytest.raises(ValueError, match="RepBlock"):
        widen(OBBModel(ModelSpec(block="c2f", width=0.125, head_ch=32)), 0.25, 64)
    with pytest.raises(ValueError, match="cannot narrow"):
        widen(OBBModel(SPEC), 0.0625, 32)
    with pytest.raises(ValueError, match="unfused"):
        widen(OBBModel(SPEC).eval().fuse(), 0.25, 64)


def test_the_command_writes_a_checkpoint_the_trainer_and_exporter_load(tmp_path: Path) -> None:
    from export_onnx import load_checkpoint

    m = _trained_like(SPEC).eval()
    ck = tmp_path / "narrow.pt"
    torch.save({"spec": SPEC.to_dict(), "ema": m.state_dict(), "info": {"iterations": 7}}, ck)
    out = tmp_path / "wide.pt"
    assert main(["--ckpt", str(ck), "--width", "0.1875", "--head-ch", "48", "--out", str(out)]) == 0
    w, info = load_checkpoint(out)
    assert w.spec == ModelSpec(block="rep", width=0.1875, depth=0.33, head_ch=48)
    assert info["info"]["widened_from"] == str(ck)
    x = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        assert torch.allclose(m(x), w(x), atol=1e-4, rtol=1e-5)


def test_a_wider_stem_alone_gives_the_same_outputs_and_its_new_channels_learn() -> None:
    m = _trained_like(SPEC).train()
    w = widen(m, 0.125, 32, stem_ch=16).train()
    assert w.spec.stem_ch == 16 and w.b0.conv.out_channels == 16 and w.b1.conv.in_channels == 16
    assert w.b1.conv.out_channels == m.b1.conv.out_channels  # nothing else widened
    _assert_same_training_outputs_and_new_stem_channels_learn(m, w)
    x = torch.rand(2, 3, 64, 96)
    with torch.no_grad():
        assert torch.allclose(m.eval()(x), w.eval().fuse()(x), atol=1e-4, rtol=1e-5)


def test_the_stem_is_kept_by_default_and_never_narrowed() -> None:
    m = widen(_trained_like(SPEC).eval(), 0.125, 32, stem_ch=24)
    assert widen(m, 0.125, 48).spec.stem_ch == 24
    with pytest.raises(ValueError, match="cannot narrow the stem"):
        widen(m, 0.125, 48, stem_ch=16)
    with pytest.raises(ValueError, match="stem_ch"):
        ModelSpec(block="rep", width=0.125, stem_ch=0)


def test_the_command_widens_the_stem(tmp_path: Path) -> None:
    from export_onnx import load_checkpoint

    m = _trained_like(SPEC).eval()
    ck = tmp_path / "narrow.pt"
    torch.save({"spec": SPEC.to_dict(), "ema": m.state_dict(), "info": {}}, ck)
    out = tmp_path / "stem.pt"
    assert main(["--ckpt", str(ck), "--width", "0.125", "--head-ch", "32", "--stem-ch", "16", "--out", str(out)]) == 0
    w, _ = load_checkpoint(out)
    assert w.spec == ModelSpec(block="rep", width=0.125, depth=0.33, head_ch=32, stem_ch=16)
    x = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        assert torch.allclose(m(x), w(x), atol=1e-4, rtol=1e-5)
