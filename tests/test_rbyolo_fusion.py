"""RB-YOLOv8-OBB: re-parameterisation (paper eq. 2-5) is exact, in torch and in onnxruntime; the fused ONNX
graph has no BatchNormalization node and no parallel RepConv branches; the export layout is YOLOv8-OBB's."""

from __future__ import annotations

import copy
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)  # the CI box and this one are small and shared; 1 thread is fastest there
onnx = pytest.importorskip("onnx")

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))

from export_onnx import export_model  # noqa: E402
from rbyolo import DFL, ModelSpec, OBBModel, RepConv, count_parameters  # noqa: E402

from companion.config import DetectorConfig  # noqa: E402
from companion.infer.detector import Detector, shipped_model_path  # noqa: E402


def _randomised(block: str, seed: int = 0) -> OBBModel:
    """A small model with non-trivial BN statistics (fresh BNs would make fusion trivially exact)."""
    torch.manual_seed(seed)
    m = OBBModel(ModelSpec(block=block, width=0.125, depth=0.33, head_ch=32))
    g = torch.Generator().manual_seed(seed)
    for mod in m.modules():
        if isinstance(mod, torch.nn.BatchNorm2d):
            n = mod.num_features
            mod.running_mean.copy_(torch.rand(n, generator=g) - 0.5)
            mod.running_var.copy_(torch.rand(n, generator=g) + 0.5)
            mod.weight.data.copy_(torch.rand(n, generator=g) + 0.5)
            mod.bias.data.copy_(torch.rand(n, generator=g) * 0.4 - 0.2)
    return m.eval()


def test_the_last_axis_dfl_equals_the_ultralytics_formulation() -> None:
    dfl = DFL(16)
    x = torch.randn(2, 64, 300, generator=torch.Generator().manual_seed(3)) * 4
    out = dfl(x)
    assert out.shape == (2, 4, 300)
    assert torch.allclose(out, dfl.forward_reference(x), atol=1e-5)
    assert float(out.min()) >= 0.0 and float(out.max()) <= 15.0


def test_one_repconv_fuses_into_a_single_3x3_conv_with_identical_output() -> None:
    torch.manual_seed(1)
    rc = RepConv(8, 8)
    for bn in (rc.bn3, rc.bn1, rc.bn0):
        assert bn is not None
        bn.running_mean.uniform_(-1, 1)
        bn.running_var.uniform_(0.5, 2)
        bn.weight.data.uniform_(0.5, 1.5)
        bn.bias.data.uniform_(-0.5, 0.5)
    rc.eval()
    x = torch.randn(2, 8, 13, 11)
    with torch.no_grad():
        y = rc(x)
        rc.fuse()
        yf = rc(x)
    assert rc.fused is not None and rc.fused.kernel_size == (3, 3)
    assert not hasattr(rc, "conv1") and not hasattr(rc, "conv3")
    assert (y - yf).abs().max().item() < 1e-5


@pytest.mark.parametrize("block", ["rep", "c2f"])
def test_fused_and_unfused_models_give_the_same_outputs_in_torch(block: str) -> None:
    m = _randomised(block)
    x = torch.rand(1, 3, 128, 192)
    with torch.no_grad():
        y = m(x)
        f = copy.deepcopy(m).fuse()
        yf = f(x)
    assert f.is_fused and not m.is_fused
    assert y.shape == (1, 6, 16 * 24 + 8 * 12 + 4 * 6)
    scale = y.abs().amax(dim=2, keepdim=True) + 1.0
    assert ((y - yf).abs() / scale).max().item() < 1e-5
    if block == "rep":
        assert count_parameters(f) < count_parameters(m)


def _parallel_conv_branches(model: onnx.ModelProto) -> int:
    """Add nodes whose two inputs are Conv outputs computed from the same tensor (the RepConv signature)."""
    producer = {o: n for n in model.graph.node for o in n.output}
    count = 0
    for n in model.graph.node:
        if n.op_type != "Add" or len(n.input) != 2:
            continue
        a, b = (producer.get(i) for i in n.input)
        if (
            a is not None
            and b is not None
            and a.op_type == "Conv"
            and b.op_type == "Conv"
            and a.input[0] == b.input[0]
        ):
            count += 1
    return count


def test_fused_onnx_export_matches_the_unfused_one_and_has_no_bn_and_no_parallel_branches(
    tmp_path: Path,
) -> None:
    import onnxruntime as ort

    m = _randomised("rep", seed=3)
    unfused = export_model(copy.deepcopy(m), tmp_path / "unfused.onnx", (128, 192), fuse=False)
    fused = export_model(copy.deepcopy(m), tmp_path / "fused.onnx", (128, 192), fuse=True)
    gu, gf = onnx.load(str(unfused)), onnx.load(str(fused))
    # the unfused graph really has the training structure (BN nodes may be folded by the exporter into
    # Convs, but the parallel 3x3 / 1x1 branches remain) ...
    assert _parallel_conv_branches(gu) > 0
    # ... and the fused one has neither
    assert not [n for n in gf.graph.node if n.op_type == "BatchNormalization"]
    assert _parallel_conv_branches(gf) == 0
    x = np.random.default_rng(0).random((1, 3, 128, 192), dtype=np.float32)
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    yu = ort.InferenceSession(str(unfused), so, providers=["CPUExecutionProvider"]).run(None, {"images": x})[
        0
    ]
    yf = ort.InferenceSession(str(fused), so, providers=["CPUExecutionProvider"]).run(None, {"images": x})[0]
    assert yu.shape == yf.shape == (1, 6, 16 * 24 + 8 * 12 + 4 * 6)
    scale = np.abs(yu).max(axis=2, keepdims=True) + 1.0
    assert (np.abs(yu - yf) / scale).max() < 1e-5
    with torch.no_grad():
        yt = m(torch.from_numpy(x)).numpy()
    assert (np.abs(yt - yf) / scale).max() < 1e-5


def test_the_export_loads_in_the_runtime_detector_with_its_input_size(tmp_path: Path) -> None:
    m = _randomised("rep")
    p = export_model(m, tmp_path / "m.onnx", (384, 640))
    det = Detector(str(p), DetectorConfig(threads=1))
    assert det.input_size == (640, 384)
    out = det.raw(np.zeros((1, 3, 384, 640), np.float32))
    assert out.shape == (1, 6, 5040)


def test_the_shipped_model_is_fused_small_and_in_the_obb_layout() -> None:
    path = shipped_model_path()
    assert path.is_file(), f"{path}: the package ships its model"
    g = onnx.load(str(path))
    assert path.stat().st_size < 10 * 1024 * 1024
    assert not [n for n in g.graph.node if n.op_type == "BatchNormalization"]
    assert _parallel_conv_branches(g) == 0
    det = Detector(None, DetectorConfig(threads=1))
    assert det.input_size == (640, 384)
