"""Tip-tilt-focus filter of the LGS slopes (split tomography)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.tomography.ttf import TTFFilter, lgs_ttf_filter, ttf_signatures


def _centres(n=10, pitch=0.8, rotation=0.1):
    c = (np.arange(n) - (n - 1) / 2) * pitch
    x, y = np.meshgrid(c, c)
    keep = np.hypot(x, y) <= n * pitch / 2
    x, y = x[keep], y[keep]
    cr, sr = math.cos(rotation), math.sin(rotation)
    return np.column_stack([cr * x - sr * y, sr * x + cr * y])


@pytest.fixture()
def filt():
    c1, c2 = _centres(), _centres(8, 1.0, -0.2)
    # a 6-slope foreign sensor sits between the two LGS segments and must pass unchanged
    n1, n2 = 2 * len(c1), 2 * len(c2)
    return TTFFilter.from_centres([c1, c2], n_slopes=n1 + 6 + n2, offsets=[0, n1 + 6]), (c1, c2)


def test_annihilates_tip_tilt_focus_and_is_idempotent(filt):
    f, (c1, c2) = filt
    rng = np.random.default_rng(0)
    s = np.zeros(f.n_slopes)
    a1, a2 = ttf_signatures(c1), ttf_signatures(c2)
    s[f.segments[0].slice] = a1 @ rng.standard_normal(3)
    s[f.segments[1].slice] = a2 @ rng.standard_normal(3)
    assert np.abs(f.apply(s)).max() < 1e-12 * np.abs(s).max()
    x = rng.standard_normal((f.n_slopes, 5))
    fx = f.apply(x)
    np.testing.assert_allclose(f.apply(fx), fx, atol=1e-12)
    # dense check (small case only): F = I − U Uᵀ symmetric projector
    u = f.basis()
    dense = np.eye(f.n_slopes) - u @ u.T
    np.testing.assert_allclose(fx, dense @ x, atol=1e-12)
    np.testing.assert_allclose(f.apply_right(x.T), x.T @ dense, atol=1e-12)
    # the foreign slopes are untouched
    gap = slice(f.segments[0].size, f.segments[1].offset)
    np.testing.assert_array_equal(fx[gap], x[gap])


def test_orthogonal_content_unchanged(filt):
    f, _ = filt
    rng = np.random.default_rng(1)
    u = f.basis()
    x = rng.standard_normal(f.n_slopes)
    x -= u @ (u.T @ x)
    np.testing.assert_allclose(f.apply(x), x, atol=1e-13)
    np.testing.assert_allclose(f.removed(x), 0.0, atol=1e-12)


def test_removed_signals_from_zernike_gradients(filt):
    f, (c1, c2) = filt
    radius = 4.0
    a2, a3, a4 = 1e-7, -2e-7, 3e-8
    s = np.zeros(f.n_slopes)
    for seg, c in zip(f.segments, (c1, c2), strict=True):
        x, y = c[:, 0], c[:, 1]
        # gradient of a2·2x/R + a3·2y/R + a4·√3(2r²/R² − 1), plus astigmatism (kept)
        gx = 2 * a2 / radius + 4 * math.sqrt(3) * a4 * x / radius**2 + 1e-8 * x
        gy = 2 * a3 / radius + 4 * math.sqrt(3) * a4 * y / radius**2 - 1e-8 * y
        s[seg.slice] = np.concatenate([gx, gy])
    z = f.removed_zernike(s, radius)
    np.testing.assert_allclose(z, [[a2, a3, a4]] * 2, rtol=1e-10)
    # the astigmatism x·e_x − y·e_y is orthogonal to focus on a symmetric grid: it stays
    out = f.apply(s)
    for seg, c in zip(f.segments, (c1, c2), strict=True):
        n = len(c)
        np.testing.assert_allclose(out[seg.slice][:n], 1e-8 * c[:, 0], atol=1e-18)
    m = np.stack([s, 2 * s], axis=1)
    assert f.removed(m).shape == (2, 3, 2)


def test_dtype_preserved_and_validation(filt):
    f, _ = filt
    x = np.random.default_rng(2).standard_normal((3, f.n_slopes)).astype(np.float32)
    y = f.apply_right(x, overwrite=True)
    assert y is x and y.dtype == np.float32
    with pytest.raises(ValueError):
        f.apply(np.zeros(f.n_slopes + 1))
    with pytest.raises(ValueError):
        TTFFilter.from_centres([np.zeros((4, 2))])  # all at one point: degenerate


def test_lgs_filter_from_config(mini_cfg):
    from morfeo_calib.config import derived

    f = lgs_ttf_filter(mini_cfg)
    lgs = [w for w in mini_cfg.wfs if w.kind == "lgs"]
    assert len(f.segments) == len(lgs)
    assert f.n_slopes == sum(derived.n_slopes(mini_cfg, w) for w in lgs)


def test_left_application_keeps_float32(filt):
    f, _ = filt
    x = np.random.default_rng(3).standard_normal((f.n_slopes, 4)).astype(np.float32)
    y = f.apply(x)
    assert y.dtype == np.float32
    np.testing.assert_allclose(y, f.apply(x.astype(np.float64)), rtol=0, atol=1e-5)
