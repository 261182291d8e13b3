"""Virtual-to-physical DM matrix Π_misreg by least-squares fit of influence functions."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.projection.misreg import virtual_to_physical


def _gaussian_ifs(points, actuators, pitch, coupling=0.3):
    r2 = ((points[:, None, :] - actuators[None, :, :]) ** 2).sum(-1)
    return np.exp(np.log(coupling) * r2 / pitch**2)


def _grid(n, pitch, shift=(0.0, 0.0), rotation=0.0):
    c = (np.arange(n) - (n - 1) / 2) * pitch
    x, y = np.meshgrid(c, c)
    p = np.column_stack([x.ravel(), y.ravel()])
    cr, sr = np.cos(rotation), np.sin(rotation)
    return p @ np.array([[cr, sr], [-sr, cr]]) + np.asarray(shift)


def test_identity_without_misregistration():
    pts = _grid(40, 0.1)
    act = _grid(8, 0.5)
    f = _gaussian_ifs(pts, act, 0.5)
    np.testing.assert_allclose(virtual_to_physical(f, f), np.eye(len(act)), atol=1e-9)


def test_recovers_an_exact_linear_relation():
    rng = np.random.default_rng(0)
    fp = rng.standard_normal((200, 12))
    t = rng.standard_normal((12, 5))
    np.testing.assert_allclose(virtual_to_physical(fp @ t, fp), t, rtol=1e-10, atol=1e-12)


def test_shifted_and_rotated_grid_is_compensated():
    pts = _grid(48, 0.1)
    ideal = _grid(8, 0.5)
    phys = _grid(8, 0.5, shift=(0.08, -0.05), rotation=np.deg2rad(2.0))
    inner = np.hypot(pts[:, 0], pts[:, 1]) < 1.6  # the illuminated part
    fi = _gaussian_ifs(pts, ideal, 0.5)
    fp = _gaussian_ifs(pts, phys, 0.5)
    pi = virtual_to_physical(fi, fp, pixel_weights=inner.astype(float))
    rng = np.random.default_rng(1)
    c = rng.standard_normal(len(ideal))
    target = fi @ c
    err_fit = np.linalg.norm((fp @ pi @ c - target)[inner])
    err_naive = np.linalg.norm((fp @ c - target)[inner])
    assert err_fit < 0.3 * err_naive
    # Π is the weighted least-squares optimum: the same as an independent lstsq
    ref = np.linalg.lstsq(fp[inner], fi[inner], rcond=None)[0]
    np.testing.assert_allclose(pi, ref, rtol=1e-6, atol=1e-8 * np.abs(ref).max())
    # regularisation trades residual for a smaller command norm
    pr = virtual_to_physical(fi, fp, pixel_weights=inner.astype(float), tikhonov_relative=0.1)
    assert np.linalg.norm(pr) < np.linalg.norm(pi)
    with pytest.raises(ValueError):
        virtual_to_physical(fi[:10], fp)
