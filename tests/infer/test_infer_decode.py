"""Decoders, temporal filter and metrics of the TEP detector (pure numpy, fast)."""

import sys

import numpy as np
import pytest

from colibri_core.heatmap import gaussian_heatmap
from colibri_infer.decode import DecoderSettings, decode, decode_paper, decode_subpixel
from colibri_infer.temporal import TepTemporalFilter, robust_tep_mean
from colibri_train.tep.metrics import tep_metrics


def _centres(n=60, seed=0, w=80, h=60):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(20, w - 20, n), rng.uniform(20, h - 20, n)])


@pytest.mark.parametrize("sigma", [1.0, 1.5, 2.0])
def test_dark_subpixel_error_below_0p1px(sigma):
    errs = []
    for c in _centres():
        hm = gaussian_heatmap(80, 60, c, sigma=sigma, radius=15)
        p, conf = decode_subpixel(hm)
        assert conf > 0.3
        errs.append(np.linalg.norm(p - c))
    assert max(errs) < 0.1


def test_centroid_subpixel_error_below_0p1px_at_paper_sigma():
    errs = [np.linalg.norm(decode_subpixel(gaussian_heatmap(80, 60, c, 1.0, 15), method="centroid")[0] - c)
            for c in _centres(seed=1)]
    assert max(errs) < 0.1


def test_paper_decoder_is_quantised():
    errs, outs = [], []
    for c in _centres(seed=2):
        p, _ = decode_paper(gaussian_heatmap(80, 60, c, 1.0, 15))
        outs.append(p)
        errs.append(np.linalg.norm(p - c))
    outs = np.array(outs)
    # the median of integer pixel coordinates is a whole or half pixel
    assert np.allclose(outs * 2, np.round(outs * 2))
    assert np.mean(errs) > 0.15          # quantisation error, which the sub-pixel decoder does not have
    assert max(errs) < 0.75


def test_not_found_for_empty_or_weak_maps():
    empty = np.zeros((40, 50), np.float32)
    for fn in (decode_paper, decode_subpixel):
        p, conf = fn(empty)
        assert p is None and conf == 0.0
    weak = 0.1 * gaussian_heatmap(50, 40, (20.3, 10.7), 1.0, 15)
    assert decode_subpixel(weak)[0] is None
    p, conf = decode_subpixel(weak, min_peak=0.05)
    assert p is not None and np.linalg.norm(p - (20.3, 10.7)) < 0.1 and conf == pytest.approx(weak.max())
    assert decode(weak, DecoderSettings(decoder="paper", min_peak=0.2))[0] is None


def test_subpixel_at_border_falls_back_to_centroid():
    hm = gaussian_heatmap(40, 30, (0.2, 15.4), 1.0, 15)
    p, _ = decode_subpixel(hm)
    assert p is not None and abs(p[1] - 15.4) < 0.2 and abs(p[0] - 0.2) < 0.6


def test_decoders_import_no_torch():
    assert "colibri_infer.decode" in sys.modules
    import subprocess

    code = ("import sys, colibri_infer.decode, colibri_infer.temporal, colibri_train.tep.metrics;"
            "assert 'torch' not in sys.modules, 'torch imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_temporal_filter_rejects_injected_outliers():
    rng = np.random.default_rng(3)
    truth = np.array([640.0, 360.0])
    filt = TepTemporalFilter(window=7, k_std=0.25)
    raw_errs, filt_errs = [], []
    for i in range(60):
        p = truth + rng.normal(0, 0.5, 2)
        if i % 7 == 3:
            p = truth + rng.uniform(80, 300, 2) * rng.choice([-1, 1], 2)   # gross outlier
        out = filt.update(p)
        raw_errs.append(np.linalg.norm(p - truth))
        if i >= 6:
            filt_errs.append(np.linalg.norm(out - truth))
    assert max(raw_errs) > 80
    assert max(filt_errs) < 2.0


def test_temporal_filter_none_frames_and_min_valid():
    filt = TepTemporalFilter(window=3, min_valid=2)
    assert filt.update(None) is None
    assert filt.update((10.0, 10.0)) is None            # one valid, needs two
    assert np.allclose(filt.update((10.0, 10.0)), (10, 10))
    filt.update(None)
    filt.update(None)
    assert filt.update(None) is None                     # stale detections aged out
    assert filt.n_valid == 0
    with pytest.raises(ValueError):
        TepTemporalFilter(window=0)


def test_robust_mean_drops_far_points_and_averages_rest():
    pts = np.array([[0.0, 0], [0.2, 0], [0, 0.2], [0.1, 0.1], [100, 100]])
    m = robust_tep_mean(pts, k_std=0.25)
    assert np.linalg.norm(m) < 0.3
    assert np.allclose(robust_tep_mean(pts[:1]), pts[0])


def test_metrics_pck_failures_and_percentages():
    gts = [np.array([10.0, 10.0])] * 4 + [None, None]
    preds = [np.array([11.0, 10.0]), np.array([10.0, 14.0]), np.array([40.0, 10.0]), None, None, np.array([1.0, 1])]
    m = tep_metrics(preds, gts, (100, 50))
    assert m["n_labelled"] == 4 and m["n_found"] == 3 and m["n_negative"] == 2
    assert m["median_px"] == pytest.approx(4.0)
    assert m["mean_px"] == pytest.approx((1 + 4 + 30) / 3)
    assert m["pck_2px"] == pytest.approx(0.25) and m["pck_5px"] == pytest.approx(0.5)
    assert m["failure_rate"] == pytest.approx(0.5)         # 30 px and not found
    assert m["false_positive_rate"] == pytest.approx(0.5)
    assert m["median_pct"] == pytest.approx(100 * 4.0 / np.hypot(100, 50))
