"""The HO chain built end to end on mini.yaml through the pipeline, checked against
independent truths: pure tip/tilt/focus phases through the closed-form sensor model,
the Wiener form of the MMSE estimator, and the factorised command matrix."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.interaction.blocks import wfs_geometry
from morfeo_calib.interaction.shack_hartmann import slopes_from_phase
from morfeo_calib.optics.misregistration import lenslet_to_pupil
from morfeo_calib.pipeline.build import elevation_nodes, plan
from morfeo_calib.pipeline.registry import default_graph
from morfeo_calib.sensors.noise import noise_covariance
from morfeo_calib.tomography.mmse import wiener_reconstructor
from morfeo_calib.tomography.stage import stacked, ttf_from_product


@pytest.fixture(scope="module")
def built(full_build):
    """The session's full mini build (every stage, from an empty store)."""
    store, items, report, _ = full_build
    products = {it.stage.name: store.read(it.key) for it in items if it.stage.variants is None}
    return store, report, products


def test_everything_builds_verifies_and_is_cached_the_second_time(mini_cfg, built):
    store, report, _ = built
    assert len(report.computed) == len(report.items) >= 8
    assert store.verify() == []
    again = plan(mini_cfg, default_graph(), store, None, elevation_nodes(mini_cfg))
    assert all(it.cached for it in again)


def _ttf_phases():
    return {
        "tip": lambda p: 1e-6 * p[:, 0],
        "tilt": lambda p: 1e-6 * p[:, 1],
        "focus": lambda p: 1e-7 * (p[:, 0] ** 2 + p[:, 1] ** 2),
    }


def _lgs_slopes(cfg, phase):
    out = []
    for w in cfg.wfs:
        if w.kind == "lgs":
            g = wfs_geometry(cfg, w.name)
            out.append(slopes_from_phase(g.segments, lenslet_to_pupil(g.grid), phase))
    return np.concatenate(out)


def test_ttf_filter_annihilates_tip_tilt_focus_and_is_idempotent(mini_cfg, built):
    _, _, prod = built
    f = ttf_from_product(mini_cfg, prod["layer_interaction"])
    for name, phase in _ttf_phases().items():
        s = _lgs_slopes(mini_cfg, phase)
        assert np.linalg.norm(f.apply(s)) < 1e-10 * np.linalg.norm(s), name
    rng = np.random.default_rng(3)
    x = rng.standard_normal(f.basis().shape[0])
    fx = f.apply(x)
    np.testing.assert_allclose(f.apply(fx), fx, atol=1e-12)
    assert np.linalg.norm(fx) < np.linalg.norm(x)


def test_reconstructor_equals_the_wiener_form(mini_cfg, built):
    _, _, prod = built
    lgs = [w.name for w in mini_cfg.wfs if w.kind == "lgs"]
    layers = [f"L{i}" for i in range(len(mini_cfg.reconstruction))]
    d = ttf_from_product(mini_cfg, prod["layer_interaction"]).apply(
        stacked(prod["layer_interaction"], "layer", lgs, layers)
    )
    cphi = np.diag(prod["reconstructor"].datasets["prior_variance"].data)
    cn = noise_covariance(mini_cfg, "lgs", 30.0).to_sparse().toarray()
    r = prod["reconstructor"].datasets["R"].data
    w = wiener_reconstructor(d, cn, cphi)
    assert np.linalg.norm(r - w) <= 1e-8 * np.linalg.norm(w)


def test_command_matrix_is_the_product_of_its_factors_and_blind_to_ttf(mini_cfg, built):
    _, _, prod = built
    mc = prod["command_matrix"].datasets["Mc"].data
    p = prod["projection"].datasets["P"].data
    r = prod["reconstructor"].datasets["R"].data
    f = ttf_from_product(mini_cfg, prod["layer_interaction"])
    s = np.random.default_rng(0).standard_normal(mc.shape[1])
    np.testing.assert_allclose(mc @ s, p @ (r @ f.apply(s)), rtol=1e-10, atol=1e-14)
    for name, phase in _ttf_phases().items():
        t = _lgs_slopes(mini_cfg, phase)
        assert np.linalg.norm(mc @ t) < 1e-8 * np.linalg.norm(mc) * np.linalg.norm(t), name


def test_polc_matrix(mini_cfg, built):
    """H = I − Mc D_DM from the stored Mc (issue 15): the runner's −Mc s − H m is then the
    pseudo-open-loop estimate minus the command. The seed's I − P R D_DM is not: R was
    computed for TTF-filtered slopes and Cn is not white, so R (I − F_TTF) D_DM ≠ 0."""
    _, _, prod = built
    h = prod["polc"].datasets["H"].data
    d_dm = prod["polc"].datasets["D_DM"].data
    mc = prod["command_matrix"].datasets["Mc"].data
    p = prod["projection"].datasets["P"].data
    r = prod["reconstructor"].datasets["R"].data
    eye = np.eye(len(h))
    assert np.linalg.norm(h - (eye - mc @ d_dm)) <= 1e-10 * np.linalg.norm(h)
    seed_form = eye - p @ r @ d_dm
    assert np.linalg.norm(h - seed_form) > 0.05 * np.linalg.norm(h)  # 0.124 on mini


def _normal_of(cfg, prod, present):
    """N of the MMSE problem over the LGS ``present`` (direct, from the products)."""
    from morfeo_calib.modes.stage import bases_from_product
    from morfeo_calib.sensors.noise import StackedNoise, wfs_slope_noise
    from morfeo_calib.tomography.mmse import normal_matrix
    from morfeo_calib.tomography.stage import degraded_ttf, layer_names, layer_prior_variances

    lgs = [w for w in cfg.wfs if w.kind == "lgs"]
    keep = [w.name for w, ok in zip(lgs, present, strict=True) if ok]
    z = cfg.atmosphere.zenith_angle_deg
    inter = prod["layer_interaction"]
    d_k = degraded_ttf(cfg, inter, keep).apply(stacked(inter, "layer", keep, layer_names(cfg)))
    cn = StackedNoise([wfs_slope_noise(cfg, w, z) for w in lgs if w.name in keep])
    cphi = layer_prior_variances(cfg, bases_from_product(prod["modal_bases"]), z)
    return normal_matrix(d_k, cn, 1.0 / cphi)


def test_degraded_command_matrices_exist_and_are_well_conditioned(mini_cfg, built):
    import itertools

    store, _, prod = built
    n = 6
    full_cond = np.linalg.cond(_normal_of(mini_cfg, prod, [True] * n))
    wfs = prod["layer_interaction"].metadata["wfs"]
    sizes = [wfs[f"LGSWFS{k}"]["n_slopes"] for k in range(1, 7)]
    edges = np.cumsum([0, *sizes])
    count = 0
    for k in (1, 2):
        for missing in itertools.combinations(range(n), k):
            v = [i not in missing for i in range(n)]
            e = store.lookup("command_matrix", {"elevation_deg": 60.0, "lgs_validity": v})
            p = store.read(e.key)
            mc = p.datasets["Mc"].data
            for i in missing:
                assert not mc[:, edges[i] : edges[i + 1]].any()
            # Losing one or two of six LGS must not make the problem ill-posed (κ₂ of the
            # direct normal matrix), and the update's λ_min(I − B_MM) bound holds.
            cond = np.linalg.cond(_normal_of(mini_cfg, prod, v))
            assert cond < 100 * full_cond
            assert cond <= full_cond / p.metadata["lambda_min"] * (1 + 1e-9)
            count += 1
    assert count == 21
    # The nominal command matrix is still found without the extra condition.
    assert store.lookup("command_matrix", {"elevation_deg": 60.0}).key == prod["command_matrix"].key


def test_ttf_signals_recover_each_lgs_tip_tilt_focus(mini_cfg, built):
    _, _, prod = built
    sig = prod["ttf_filter"].datasets["signals"].data
    s = _lgs_slopes(mini_cfg, lambda p: 1e-6 * p[:, 0] + 1e-7 * (p[:, 0] ** 2 + p[:, 1] ** 2))
    out = (sig @ s).reshape(6, 3)
    # Focus OPD a r² has curvature signature slopes = 2a·position → 2e-7 rad/m.
    np.testing.assert_allclose(out[:, 2], 2e-7, rtol=1e-9)
    tt = np.hypot(out[:, 0], out[:, 1])  # lenslet axes are rotated: the norm is invariant
    np.testing.assert_allclose(tt, 1e-6, rtol=1e-9)


_PATTERNS = [(i,) for i in range(6)] + [(i, j) for i in range(6) for j in range(i + 1, 6)]


@pytest.mark.parametrize("missing", _PATTERNS)
def test_degraded_products_equal_the_direct_mmse_solve(mini_cfg, built, missing):
    """The Woodbury-updated degraded Mc and H equal a direct MMSE solve over the valid
    LGS only (the oracle: their own slopes, TTF filter and noise) to ≤ 1e-8 relative."""
    from morfeo_calib.modes.stage import bases_from_product
    from morfeo_calib.projection.command import command_matrix, polc_from_command
    from morfeo_calib.projection.stage import dm_names, pi_block
    from morfeo_calib.sensors.noise import StackedNoise, wfs_slope_noise
    from morfeo_calib.tomography.mmse import mmse_reconstructor
    from morfeo_calib.tomography.stage import degraded_ttf, layer_names, layer_prior_variances

    store, _, prod = built
    lgs = [w for w in mini_cfg.wfs if w.kind == "lgs"]
    present = [i not in missing for i in range(len(lgs))]
    keep = [w.name for w, ok in zip(lgs, present, strict=True) if ok]
    z = mini_cfg.atmosphere.zenith_angle_deg
    inter = prod["layer_interaction"]
    d_k = stacked(inter, "layer", keep, layer_names(mini_cfg))
    ttf_k = degraded_ttf(mini_cfg, inter, keep)
    cn = StackedNoise([wfs_slope_noise(mini_cfg, w, z) for w in lgs if w.name in keep])
    cphi = layer_prior_variances(mini_cfg, bases_from_product(prod["modal_bases"]), z)
    r_direct, _ = mmse_reconstructor(ttf_k.apply(d_k), cn, 1.0 / cphi)
    pi = pi_block(mini_cfg, prod["virtual_to_physical"])
    mc_direct = command_matrix(r_direct, p=prod["projection"].datasets["P"].data, pi=pi, ttf=ttf_k)
    d_dm = stacked(prod["interaction"], "dm", keep, dm_names(mini_cfg))
    h_direct = polc_from_command(mc_direct, d_dm)

    el = 90.0 - z
    e = store.lookup("command_matrix", {"elevation_deg": el, "lgs_validity": present})
    got = store.read(e.key)
    sizes = [inter.metadata["wfs"][w.name]["n_slopes"] for w in lgs]
    cols = np.concatenate(
        [
            np.arange(a, a + n)
            for a, n, ok in zip(np.cumsum([0, *sizes])[:-1], sizes, present, strict=True)
            if ok
        ]
    )
    mc = got.datasets["Mc"].data
    rel = np.linalg.norm(mc[:, cols] - mc_direct) / np.linalg.norm(mc_direct)
    assert rel <= 1e-8, rel
    h = got.datasets["H"].data
    assert np.linalg.norm(h - h_direct) / np.linalg.norm(h_direct) <= 1e-8
    assert got.metadata["method"].startswith("woodbury")


def test_stages_spend_the_flops_the_plan_says(mini_cfg, built):
    """The slope-space stage counts the flops of its products; the plan estimated them."""
    store, report, prod = built
    (it,) = [i for i in report.items if i.stage.name == "slope_space_matrix"]
    assert prod["slope_space_matrix"].metadata["flops"] == it.estimate.flops
    for i in report.items:
        if i.stage.name == "degraded_command_matrix":
            assert store.read(i.key).metadata["flops"] == i.estimate.flops
