"""The HO chain built end to end on mini.yaml through the pipeline, checked against
independent truths: pure tip/tilt/focus phases through the closed-form sensor model,
the Wiener form of the MMSE estimator, and the factorised command matrix."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.interaction.blocks import wfs_geometry
from morfeo_calib.interaction.shack_hartmann import slopes_from_phase
from morfeo_calib.optics.misregistration import lenslet_to_pupil
from morfeo_calib.pipeline.build import elevation_nodes, plan, run_plan
from morfeo_calib.pipeline.executors import make_executor
from morfeo_calib.pipeline.registry import default_graph
from morfeo_calib.products.store import Store
from morfeo_calib.sensors.noise import noise_covariance
from morfeo_calib.tomography.mmse import wiener_reconstructor
from morfeo_calib.tomography.stage import stacked, ttf_from_product


@pytest.fixture(scope="module")
def built(mini_cfg, tmp_path_factory):
    store = Store(tmp_path_factory.mktemp("store"))
    items = plan(mini_cfg, default_graph(), store, None, elevation_nodes(mini_cfg))
    report = run_plan(mini_cfg, items, store, make_executor(workers=2))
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
    _, _, prod = built
    h = prod["polc"].datasets["H"].data
    d_dm = prod["polc"].datasets["D_DM"].data
    p = prod["projection"].datasets["P"].data
    mc = prod["command_matrix"].datasets["Mc"].data
    np.testing.assert_allclose(h, np.eye(len(h)) - mc @ d_dm, atol=1e-12)  # Mc = P R F_TTF


def test_degraded_command_matrices_exist_and_are_well_conditioned(mini_cfg, built):
    import itertools

    store, _, prod = built
    n = 6
    full_cond = prod["reconstructor"].metadata["condition_estimate"]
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
            # Losing one or two of six LGS must not make the problem ill-posed.
            assert p.metadata["condition_estimate"] < 100 * full_cond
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
