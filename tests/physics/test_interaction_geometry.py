"""Physics of the geometric Shack-Hartmann response (issue 4 acceptance).

Truths: analytic gradients of piston, tilt and focus; exact geometric equivalences
(a shifted, rotated or magnified DM is the same DM with moved actuators; an LGS cone on
a plane at altitude is a compressed, shifted grid on the ground); analytic derivatives of
the Gaussian for the mis-registration sensitivities.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.config import derived
from morfeo_calib.interaction.blocks import (
    interaction_block,
    interaction_blocks,
    misregistration_sensitivities,
    wfs_geometry,
)
from morfeo_calib.interaction.shack_hartmann import slopes_from_phase
from morfeo_calib.modes.influence import GaussianInfluence
from morfeo_calib.modes.low_order import low_order_commands
from morfeo_calib.modes.planes import PlaneModel, dm_model, plane_models
from morfeo_calib.optics.grids import square_grid_positions
from morfeo_calib.optics.misregistration import Misregistration, rotation_matrix

WFS_CASES = ["LGSWFS2", "LOWFS3", "REFWFS1", "LOWFS1"]  # rotated LGS, 2×2, 4×4, 1×1


def _plane(pm: PlaneModel, positions=None, pitch=None, distance=None) -> PlaneModel:
    g = pm.influence
    return PlaneModel(
        pm.name,
        pm.kind,
        pm.distance_m if distance is None else distance,
        pm.positions if positions is None else positions,
        g if pitch is None else GaussianInfluence(pitch, g.coupling),
        pm.metapupil_m,
        pm.inner_diameter_m,
        pm.basis,
        pm.first_mode,
        pm.n_modes,
    )


@pytest.mark.parametrize("wfs", WFS_CASES)
@pytest.mark.parametrize("plane", ["M4", "DM1"])
def test_piston_and_tilt(mini_cfg, wfs, plane):
    geom = wfs_geometry(mini_cfg, wfs)
    pm = plane_models(mini_cfg)[plane]
    blk = interaction_block(mini_cfg, geom, pm)
    amap = blk.plane_map
    n = geom.segments.n_valid
    # piston → 0 slopes, every subaperture (partially lit ones too)
    s = slopes_from_phase(geom.segments, amap, lambda q: np.full(len(q), 3.7e-6))
    assert np.abs(s).max() < 1e-18
    # a tilt t [rad] of the plane → slope k · R(−ρ) t, uniform (k: cone compression)
    t = np.array([2e-6, -1.3e-6])
    s = slopes_from_phase(geom.segments, amap, lambda q: q @ t)
    src = geom.source
    k = 1.0 if math.isinf(src.range_m) else 1.0 - pm.distance_m / src.range_m
    want = k * rotation_matrix(-geom.grid.rotation) @ t
    np.testing.assert_allclose(s[:n], want[0], rtol=1e-12)
    np.testing.assert_allclose(s[n:], want[1], rtol=1e-12)
    assert len(s) == 2 * n == geom.n_slopes


@pytest.mark.parametrize("wfs", WFS_CASES)
def test_focus_slopes_are_linear_in_position_and_ordered(mini_cfg, wfs):
    """Focus Z4 = √3(2r²/R² − 1): x slopes 4√3 u_c/R², y slopes 4√3 v_c/R² (lenslet frame).

    (u_c, v_c) is the centroid of each subaperture's lit part (its centre when fully lit),
    in the order x slopes then y slopes, valid subapertures row-major.
    """
    geom = wfs_geometry(mini_cfg, wfs)
    blk = interaction_block(mini_cfg, geom, "L0")  # ground layer, NGS/LGS alike
    seg = geom.segments
    r = 4.0
    s = slopes_from_phase(
        seg, blk.plane_map, lambda q: math.sqrt(3) * (2 * (q**2).sum(1) / r**2 - 1)
    )
    src = geom.source
    k = 1.0 if math.isinf(src.range_m) else 1.0  # plane at 0 m: no compression
    coef = 4 * math.sqrt(3) / r**2 * k
    np.testing.assert_allclose(s[: seg.n_valid], coef * seg.centroid[:, 0], rtol=0, atol=1e-13)
    np.testing.assert_allclose(s[seg.n_valid :], coef * seg.centroid[:, 1], rtol=0, atol=1e-13)
    full = seg.fully_lit
    np.testing.assert_allclose(seg.centroid[full], seg.centres[full], atol=1e-12)
    # centres follow the valid map in row-major order of the lenslet grid
    uu, vv = geom.grid.centres_local()
    ii, jj = np.nonzero(
        derived.valid_subaperture_map(mini_cfg, next(w for w in mini_cfg.wfs if w.name == wfs))
    )
    np.testing.assert_allclose(seg.centres, np.column_stack([uu[ii, jj], vv[ii, jj]]))


def test_dm_tilt_command_gives_uniform_slopes(mini_cfg):
    """The full chain on a DM: least-squares tip/tilt commands → slopes ≈ the gradient.

    A fine DM (pitch 0.25 m, fitted over 13 m around the 8 m pupil) keeps the fitting
    error of the Gaussian IFs small; what remains is that error, not the SH model.
    """
    base = dm_model(mini_cfg, "M4")
    pos = square_grid_positions(6.5, 0.25)
    pm = _plane(base, positions=pos, pitch=0.25, distance=0.0)
    geom = wfs_geometry(mini_cfg, "LGSWFS2")  # rotated 10×10, partially lit edges
    d = interaction_block(mini_cfg, geom, pm).zonal
    c = low_order_commands(["tip", "tilt"], pos, pm.influence, 13.0)
    s = d @ c
    n = geom.segments.n_valid
    grad = 2.0 / 6.5  # Z2 = 2x/R, Z3 = 2y/R: gradient 2/R per m of coefficient
    want = rotation_matrix(-geom.grid.rotation) @ (grad * np.eye(2))  # lenslet frame
    full = np.concatenate([geom.segments.fully_lit] * 2)
    err = np.abs(s - np.repeat(want, n, axis=0)) / grad
    # fully lit: the fit ripple averages over the subaperture; lit slivers next to
    # spiders and edges see it locally
    assert err[full].max() < 1e-3, err[full].max()
    assert err.max() < 5e-3, err.max()


def test_pure_shift_equals_shifted_grid(mini_cfg):
    geom = wfs_geometry(mini_cfg, "LGSWFS1")
    pm = dm_model(mini_cfg, "DM2")
    mis = Misregistration(shift_x_m=0.23, shift_y_m=-0.11)
    a = interaction_block(mini_cfg, geom, pm, misregistration=mis).zonal.toarray()
    moved = _plane(pm, positions=pm.positions + [0.23, -0.11])
    b = interaction_block(mini_cfg, geom, moved).zonal.toarray()
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * np.abs(b).max())
    assert np.abs(a - interaction_block(mini_cfg, geom, pm).zonal.toarray()).max() > 0.05


def test_rotation_and_magnification_equal_moved_grids(mini_cfg):
    geom = wfs_geometry(mini_cfg, "LGSWFS3")
    pm = dm_model(mini_cfg, "M4")
    rho, m = math.radians(2.5), 0.03
    a = interaction_block(
        mini_cfg, geom, pm, misregistration=Misregistration(rotation_rad=rho)
    ).zonal.toarray()
    rot = _plane(pm, positions=pm.positions @ rotation_matrix(rho).T)  # isotropic IFs
    b = interaction_block(mini_cfg, geom, rot).zonal.toarray()
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * np.abs(b).max())
    # magnification: positions and IF widths scale by 1 + m
    a = interaction_block(
        mini_cfg, geom, pm, misregistration=Misregistration(magnification=m)
    ).zonal.toarray()
    mag = _plane(pm, positions=pm.positions * (1 + m), pitch=pm.influence.pitch * (1 + m))
    b = interaction_block(mini_cfg, geom, mag).zonal.toarray()
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * np.abs(b).max())


def test_lgs_cone_on_a_plane_at_altitude(mini_cfg):
    """A plane at h seen from an LGS at range H ≡ a ground plane with the grid mapped back.

    Pupil point p meets the plane at k p + θh (k = 1 − h/H), so actuator a acts like an
    actuator at (a − θh)/k with a pitch p/k on the ground, seen from an NGS on-axis.
    """
    geom = wfs_geometry(mini_cfg, "LGSWFS5", zenith_angle_deg=45.0)
    src = geom.source
    assert src.range_m == pytest.approx(90e3 * math.sqrt(2))
    pm = dm_model(mini_cfg, "DM1")
    h = pm.distance_m
    k = 1 - h / src.range_m
    a = interaction_block(mini_cfg, geom, pm).zonal.toarray()
    th = np.array([src.theta_x, src.theta_y])
    ground = _plane(
        pm, positions=(pm.positions - th * h) / k, pitch=pm.influence.pitch / k, distance=0.0
    )
    b = interaction_block(mini_cfg, geom, ground).zonal.toarray()
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * np.abs(b).max())
    fp = interaction_block(mini_cfg, geom, pm).footprint
    assert fp.diameter == pytest.approx(8.0 * k)
    assert (fp.x, fp.y) == pytest.approx((th[0] * h, th[1] * h))


def _analytic_sensitivity(geom, amap, pos, g, t_vec, t_mat, order=24):
    """Mean over each fully lit subaperture of ∂/∂u, ∂/∂v of ∇g(p − a)·(−(T p + t))."""
    seg = geom.segments
    full = np.nonzero(seg.fully_lit)[0]
    d = geom.grid.pitch
    xg, wg = np.polynomial.legendre.leggauss(order)
    tt = 0.5 * (xg + 1.0) * d
    ww = np.outer(0.5 * wg, 0.5 * wg)
    uu, vv = np.meshgrid(tt, tt)
    c0 = seg.centres[full] - 0.5 * d
    p = amap(np.stack([c0[:, 0, None, None] + uu, c0[:, 1, None, None] + vv], -1))
    out = np.zeros((2 * len(full), len(pos)))
    alpha = g.alpha
    gen = p @ t_mat.T + t_vec  # T p + t
    for k, a in enumerate(pos):
        dd = p - a
        gv = g.values(dd)
        grad = -2 * alpha * dd * gv[..., None]
        hess = (4 * alpha**2 * dd[..., :, None] * dd[..., None, :] - 2 * alpha * np.eye(2)) * gv[
            ..., None, None
        ]
        # ∂h/∂p_j, h = −∇g · (T p + t)
        dh = -(np.einsum("...ij,...i->...j", hess, gen) + grad @ t_mat)
        duv = dh @ amap.a  # (∂/∂u, ∂/∂v)
        mean = np.einsum("pijk,ij->pk", duv, ww)
        out[: len(full), k] = mean[:, 0]
        out[len(full) :, k] = mean[:, 1]
    return full, out


def test_misregistration_sensitivities_match_analytic_derivatives(mini_cfg):
    geom = wfs_geometry(mini_cfg, "LGSWFS1")
    pm = dm_model(mini_cfg, "M4")
    sens = misregistration_sensitivities(mini_cfg, geom, pm)
    amap = interaction_block(mini_cfg, geom, pm).plane_map
    generators = {
        "shift_x_m": ([1.0, 0.0], np.zeros((2, 2))),
        "shift_y_m": ([0.0, 1.0], np.zeros((2, 2))),
        "rotation_rad": ([0.0, 0.0], np.array([[0.0, -1.0], [1.0, 0.0]])),
        "magnification": ([0.0, 0.0], np.eye(2)),
        "anamorphosis_0": ([0.0, 0.0], np.diag([1.0, -1.0])),
        "anamorphosis_45": ([0.0, 0.0], np.array([[0.0, 1.0], [1.0, 0.0]])),
    }
    n = geom.segments.n_valid
    for name, (t_vec, t_mat) in generators.items():
        full, ref = _analytic_sensitivity(
            geom, amap, pm.positions, pm.influence, np.array(t_vec), t_mat
        )
        got = sens[name].toarray()[np.concatenate([full, n + full])]
        assert np.abs(got - ref).max() <= 1e-5 * np.abs(ref).max(), name
    # first-order prediction of a small finite mis-registration
    mis = Misregistration(0.02, -0.01, 2e-3, 1e-3, 0.0, 0.0)
    d0 = interaction_block(mini_cfg, geom, pm).zonal
    d1 = interaction_block(mini_cfg, geom, pm, misregistration=mis).zonal
    pred = d0 + sum(getattr(mis, k) * sens[k] for k in sens)
    assert (abs(d1 - pred)).max() < 0.05 * abs(d1 - d0).max()


def test_interaction_blocks_cover_the_configuration(mini_cfg):
    out = interaction_blocks(
        mini_cfg, zenith_angle_deg=30.0, misreg={"DM2": Misregistration(shift_x_m=0.1)}
    )
    names = [w.name for w in mini_cfg.wfs]
    planes = [d.name for d in mini_cfg.dms] + [f"L{i}" for i in range(3)]
    assert list(out["blocks"]) == [(w, p) for w in names for p in planes]
    for (w, p), blk in out["blocks"].items():
        basis = out["bases"][p]
        assert blk.zonal.shape == (out["wfs"][w].n_slopes, out["planes"][p].n_actuators)
        np.testing.assert_allclose(blk.modal, blk.zonal @ basis.m2c)
        assert blk.modal.dtype == np.float64
        assert (blk.misregistration is not None) == (p == "DM2")
    # blocks are independent: the per-block function gives the same matrix
    one = interaction_block(mini_cfg, "LGSWFS4", "DM2", 30.0, Misregistration(shift_x_m=0.1))
    assert abs(one.zonal - out["blocks"][("LGSWFS4", "DM2")].zonal).max() == 0.0
    with pytest.raises(ValueError, match="virtual"):
        interaction_block(mini_cfg, "LGSWFS4", "L1", misregistration=Misregistration())
