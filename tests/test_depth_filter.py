"""Depth denoising: noise estimated from the data, noisy views smoothed, clean ones and edges kept."""

from __future__ import annotations

import numpy as np

from iaao_twin import depth_filter as df

FX = 300.0


def _slanted_plane_with_step(h=120, w=160):
    """(H, W) metres: a plane tilted in x at ~2 m, a 10 cm-closer block on its right third, a hole."""
    x = np.arange(w)[None, :].repeat(h, 0)
    d = 2.0 + 0.002 * x + 0.001 * np.arange(h)[:, None]
    d[:, 2 * w // 3:] -= 0.10
    d[:20, :20] = 0.0  # no depth
    return d


def test_noise_estimate_and_smoothing():
    rng = np.random.default_rng(0)
    clean = _slanted_plane_with_step()
    sigma = 0.006  # 6 mm, about one pixel footprint (2 m / 300 px)
    noisy = np.where(clean > 0, clean + rng.normal(0, sigma, clean.shape), 0.0)
    est = df.noise_sigma(noisy)
    assert 0.8 * sigma < est < 1.2 * sigma
    out, ratio = df.denoise(noisy, FX)
    assert ratio > df.DepthFilterConfig().min_noise_footprints
    ok = clean > 0
    err_before = np.abs(noisy - clean)[ok]
    err_after = np.abs(out - clean)[ok]
    assert np.median(err_after) < 0.4 * np.median(err_before)
    # the 10 cm step stays a step: no pixel next to it is pulled halfway across
    cols = slice(2 * clean.shape[1] // 3 - 2, 2 * clean.shape[1] // 3 + 2)
    assert np.max(np.abs(out - clean)[:, cols]) < 0.03
    # pixels without depth stay without depth, and valid ones next to them are not dragged towards 0
    assert np.all(out[:20, :20] == 0)
    assert np.all(out[ok] > 1.5)


def test_clean_depth_passes_through_untouched():
    clean = np.round(_slanted_plane_with_step() * 1000) / 1000  # depth PNGs in millimetres
    out, ratio = df.denoise(clean, FX)
    assert ratio < df.DepthFilterConfig().min_noise_footprints
    np.testing.assert_array_equal(out, clean.astype(np.float32))


def test_unknown_noise_on_empty_depth():
    out, ratio = df.denoise(np.zeros((32, 32)), FX)
    assert np.isnan(ratio) and not out.any()
