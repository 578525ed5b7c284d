"""Table-4 metrics, Spearman's rho and the ``companion eval localization`` command."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from companion.cli import main
from companion.domain import OrientedBox
from companion.evaluation.localization_eval import PARAMS, metrics, perturb_like_detector, spearman_rho


def test_spearman_rho_matches_scipy_including_ties() -> None:
    stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(0)
    x = rng.normal(size=200)
    y = x + rng.normal(scale=0.5, size=200)
    assert spearman_rho(x, y) == pytest.approx(stats.spearmanr(x, y).statistic, abs=1e-12)
    xt = np.round(x)  # many ties
    assert spearman_rho(xt, y) == pytest.approx(stats.spearmanr(xt, y).statistic, abs=1e-12)
    assert spearman_rho([1, 2, 3], [3, 2, 1]) == pytest.approx(-1.0)
    assert math.isnan(spearman_rho([1, 1, 1], [1, 2, 3]))


def test_metrics_wrap_the_angle_and_define_the_relative_errors() -> None:
    gt = np.array([[100.0, 50.0, 80.0, 8.0, 89.0], [200.0, 100.0, 40.0, 4.0, -30.0],
                   [300.0, 150.0, 60.0, 6.0, 10.0]])
    est = gt.copy()
    est[0, 4] = -89.0  # 2 deg off across the wrap
    est[1, 0] = 210.0  # 5 % off in x
    m = metrics(est, gt)
    assert set(m) == set(PARAMS)
    assert m["angle"]["mae"] == pytest.approx(2.0 / 3)
    assert m["angle"]["mre"] == pytest.approx(2.0 / 3 / 90.0)
    assert m["angle"]["rho"] == pytest.approx(1.0)
    assert m["x"]["mre"] == pytest.approx(0.05 / 3)
    assert m["x"]["mre_paper"] == pytest.approx((10.0 / 3) / 200.0)
    assert m["w"]["mae"] == 0.0 and m["w"]["rho"] == pytest.approx(1.0)


def test_detector_like_perturbation_keeps_a_valid_box_near_the_truth() -> None:
    rng = np.random.default_rng(1)
    b = OrientedBox(400.0, 200.0, 100.0, 10.0, 0.4)
    for _ in range(50):
        p = perturb_like_detector(b, rng)
        assert p.length_px >= p.width_px > 0
        assert math.hypot(p.cx_px - b.cx_px, p.cy_px - b.cy_px) < 40


def test_eval_localization_command_prints_table_4_and_writes_json(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "loc.json"
    args = ["eval", "localization", "--n", "4", "--seed", "3", "--coarse", "perturbed", "--json", str(out)]
    rc = main(args)
    assert rc == 0
    text = capsys.readouterr().out
    assert "NO DETECTOR USED" in text
    assert "coarse" in text and "fine" in text and "distance" in text
    d = json.loads(out.read_text())
    assert d["n"] == 4 and d["coarse_source"] == "perturbed-truth"
    for part in ("coarse", "fine"):
        assert set(d[part]) == set(PARAMS)
        for p in PARAMS:
            assert set(d[part][p]) >= {"mae", "mre", "rmse", "rho"}
    assert d["distance"]["n"] + d["distance"]["n_none"] == 4
    assert d["fine"]["h"]["mae"] < d["coarse"]["h"]["mae"]


def test_eval_localization_rejects_a_tiny_n(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eval", "localization", "--n", "1"]) == 2
    assert "--n" in capsys.readouterr().err
