"""The NCPA model's geometry against independent truths: slopes of a pupil Zernike equal
its analytic gradient at the illuminated centroid of each subaperture (exact for the
quadratic Z5/Z6), along the rotated lenslet axes; the pupil DM's modes fit a low-order Zernike; the
asterism rotation rotates the NGS positions; the field model is zero at the field centre."""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.config.models import NCPA, RefNCPATerm
from morfeo_calib.interaction.blocks import wfs_geometry
from morfeo_calib.modes.planes import modal_basis, plane_models
from morfeo_calib.ncpa.model import (
    modal_images,
    ngs_field_positions,
    pupil_dm,
    ref_coefficients,
    zernike_slopes,
)
from morfeo_calib.optics.misregistration import lenslet_to_pupil
from morfeo_calib.units import ARCSEC


@pytest.mark.parametrize("wfs", ["LGSWFS2", "REFWFS1"])
def test_zernike_slopes_are_the_gradient_along_the_lenslet_axes(mini_cfg, wfs):
    r = 0.5 * mini_cfg.telescope.diameter_m
    g = zernike_slopes(mini_cfg, wfs, (5, 6))
    geom = wfs_geometry(mini_cfg, wfs)
    amap = lenslet_to_pupil(geom.grid)
    seg = geom.segments
    # a linear gradient averaged over the illuminated part of a subaperture is its value at
    # the illuminated centroid (exact for the quadratic Z5/Z6, partly lit subapertures too)
    lit = np.ones(seg.n_valid, bool)
    c = amap(seg.centroid)  # pupil frame
    eu = amap.linear(np.array([[1.0, 0.0]]))[0]
    ev = amap.linear(np.array([[0.0, 1.0]]))[0]
    grads = {
        5: np.column_stack([2 * math.sqrt(6) * c[:, 1], 2 * math.sqrt(6) * c[:, 0]]) / r**2,
        6: np.column_stack([2 * math.sqrt(6) * c[:, 0], -2 * math.sqrt(6) * c[:, 1]]) / r**2,
    }
    n = seg.n_valid
    for k, j in enumerate((5, 6)):
        expected_x = grads[j] @ eu
        expected_y = grads[j] @ ev
        np.testing.assert_allclose(g[:n, k][lit], expected_x[lit], rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(g[n:, k][lit], expected_y[lit], rtol=1e-9, atol=1e-15)


def test_pupil_dm_modes_fit_low_order_zernikes(mini_cfg):
    from morfeo_calib.modes.influence import influence_matrix
    from morfeo_calib.modes.zernike import zernike_basis
    from morfeo_calib.projection.stage import _pupil_points

    dm = pupil_dm(mini_cfg)
    assert dm.name == "M4"
    planes = plane_models(mini_cfg)
    m2c = {d.name: np.zeros((planes[d.name].n_actuators, d.n_modes)) for d in mini_cfg.dms}
    m2c["M4"] = modal_basis(mini_cfg, planes["M4"]).m2c
    basis = (5, 6, 7, 8, 11)
    m = modal_images(mini_cfg, basis, m2c)
    assert m.shape == (sum(d.n_modes for d in mini_cfg.dms), len(basis))
    assert np.all(m[70:] == 0.0)  # only the pupil DM carries a pupil-plane aberration
    pts, _ = _pupil_points(mini_cfg)
    f = np.asarray(
        influence_matrix(planes["M4"].positions, planes["M4"].influence, pts) @ m2c["M4"]
    )
    z = zernike_basis(list(basis), pts[:, 0], pts[:, 1], 0.5 * mini_cfg.telescope.diameter_m)
    rel = np.linalg.norm(f @ m[:70] - z, axis=0) / np.linalg.norm(z, axis=0)
    # measured: 0.027, 0.031, 0.060, 0.060, 0.183 (the 70 M4 KL modes at 0.8 m pitch on the
    # 8 m pupil: spherical is the hardest)
    assert np.all(rel[:4] < 0.08) and rel[4] < 0.25, rel


def test_asterism_rotation_and_field_model(mini_cfg):
    p0 = ngs_field_positions(mini_cfg, ["NGS1"], 0.0)[0]
    p90 = ngs_field_positions(mini_cfg, ["NGS1"], 90.0)[0]
    np.testing.assert_allclose(p90, [-p0[1], p0[0]], atol=1e-15)
    assert np.hypot(*p0) == pytest.approx(46.2 * ARCSEC)
    ncpa = NCPA(ref_terms=(RefNCPATerm(noll=5, x_nm=20.0, yy_nm=10.0),))
    r_tech = 80 * ARCSEC
    c = ref_coefficients(ncpa, (5, 6), np.array([[0.0, 0.0], [r_tech, 0.0], [0, -r_tech]]), 160.0)
    np.testing.assert_allclose(c / 1e-9, [[0, 0], [20, 0], [10, 0]], atol=1e-12)
