"""The loop analysis of what the mini products close (issue 15): POLC consistency, the
whole-loop identity, and the gate's rejection of loops that are not robust or stable."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest

from morfeo_calib.products.product import Dataset
from morfeo_calib.products.store import Store
from morfeo_calib.projection.command import polc_matrix
from morfeo_calib.runner.gate import validate
from morfeo_calib.runner.loop import load_products
from morfeo_calib.runner.loop_analysis import analyze_products, loop_analysis_checks

ELEV = 60.0


@pytest.fixture(scope="module")
def products(mini_cfg, gate_store):
    return load_products(mini_cfg, gate_store, ELEV)


@pytest.fixture(scope="module")
def seed_form_h(mini_cfg, gate_store, products):
    """The former H = I − Π P R D_DM (the seed's form, Π = I on mini)."""
    r = gate_store.read(gate_store.lookup("reconstructor", {"elevation_deg": ELEV}).key)
    p = gate_store.read(gate_store.lookup("projection", {}).key)
    return polc_matrix(p.datasets["P"].data, r.datasets["R"].data, products.d_dm)


def _failed(checks) -> set[str]:
    return {c.name for c in checks if not c.passed}


def test_polc_law_is_the_pseudo_open_loop_estimate_minus_the_command(products):
    mc, h, d = products.mc, products.h, products.d_dm
    eye = np.eye(h.shape[0])
    assert np.linalg.norm(h - (eye - mc @ d)) <= 1e-10 * np.linalg.norm(h)
    rng = np.random.default_rng(0)
    s, m = rng.normal(size=mc.shape[1]) * 1e-6, rng.normal(size=h.shape[0]) * 1e-7
    law = -mc @ s - h @ m
    pol = -mc @ (s - d @ m) - m
    assert np.linalg.norm(law - pol) <= 1e-10 * np.linalg.norm(pol)


def test_seed_form_h_reproduces_the_finding(products, seed_form_h):
    """Finding 1: the old H is 12 % away from I − Mc D_DM; its loop gains spread over
    0.76–1.27 and three modes exceed ‖S‖∞ = 2 while the scalar analysis says 1.838."""
    h, mc, d = seed_form_h, products.mc, products.d_dm
    rel = np.linalg.norm(h - (np.eye(h.shape[0]) - mc @ d)) / np.linalg.norm(h)
    assert 0.05 < rel < 0.2
    lam = np.linalg.eigvals(h + mc @ d)
    assert lam.real.min() < 0.8 and lam.real.max() > 1.2


def test_whole_loop_of_the_default_products(mini_cfg, products):
    res = analyze_products(mini_cfg, products)
    assert set(res) == {"ho", "lo_tip_tilt", "lo_focus", "ref"}
    ho = res["ho"]
    # H + Mc D_DM = I: every HO mode at loop gain 1, the scalar analysis exactly
    np.testing.assert_allclose(ho.loop_gains, 1.0, atol=1e-9)
    assert ho.worst_sensitivity_peak == pytest.approx(ho.scalar_sensitivity_peak, rel=0.01)
    assert ho.worst_sensitivity_peak == pytest.approx(1.8383, abs=1e-4)
    assert all(a.n_unstable == 0 for a in res.values())
    # the multirate LO tip-tilt loop is the IIR inside the complementary filter
    assert res["lo_tip_tilt"].worst_sensitivity_peak == pytest.approx(1.450, abs=2e-3)
    assert not _failed(loop_analysis_checks(mini_cfg, products))


def test_the_build_stores_the_analysis(gate_store):
    meta = gate_store.read(gate_store.lookup("polc", {"elevation_deg": ELEV}).key).metadata
    la = meta["loop_analysis"]
    assert meta["definition"] == "H = I - Mc D_DM" and la["law"] == "polc"
    assert la["n_unstable"] == 0 and la["n_above_limit"] == 0
    assert la["worst_sensitivity_peak"] == pytest.approx(la["scalar_sensitivity_peak"], rel=1e-9)
    filters = gate_store.read(gate_store.lookup("temporal_filters", {}).key)
    assert float(filters.datasets["lo_tip_tilt/tracking_gain"].data) == 0.02
    assert filters.metadata["analysis"]["lo_tip_tilt"]["noise_variance_gain"] > 0


def test_gate_rejects_the_old_inconsistent_h(mini_cfg, products, seed_form_h):
    bad = dataclasses.replace(products, h=seed_form_h)
    checks = {c.name: c for c in loop_analysis_checks(mini_cfg, bad)}
    c = checks["ho_worst_mode_sensitivity_peak"]
    assert not c.passed and c.value == pytest.approx(2.28, abs=0.01)


def test_gate_rejects_an_integrator_with_an_unstable_loop_matrix(mini_cfg, products):
    """Finding 2: eig(Mc D_DM) has values of negative real part (min −3.55e-3 ± 3.05e-3j):
    with the integrator law those modes drift away."""
    bad = dataclasses.replace(products, law="integrator")
    a = analyze_products(mini_cfg, bad)["ho"]
    assert a.n_unstable >= 5
    lam = a.loop_gains[~a.stable]
    assert lam.real.min() == pytest.approx(-3.55e-3, abs=1e-4)
    assert {"ho_unstable_modes", "ho_worst_mode_sensitivity_peak"} <= _failed(
        loop_analysis_checks(mini_cfg, bad)
    )


def test_gate_rejects_a_tracking_gain_above_the_robust_limit(mini_cfg, products):
    """Finding 3: g_track adds a pole at z = 1 around the IIR; at 0.15 ‖S‖∞ ≈ 2.39 > 2."""
    bad = dataclasses.replace(products, lo=dataclasses.replace(products.lo, tracking_gain=0.15))
    checks = {c.name: c for c in loop_analysis_checks(mini_cfg, bad)}
    c = checks["lo_tip_tilt_worst_mode_sensitivity_peak"]
    assert not c.passed and c.value == pytest.approx(2.39, abs=0.01)


def test_validate_fails_a_store_with_the_old_h(mini_cfg, gate_store, seed_form_h, tmp_path):
    """Through ``validate``: the closed-loop checks alone let the old H through (it was
    the default product); the loop analysis check does not."""
    dst = Store(shutil.copytree(gate_store.root, tmp_path / "old_h"))
    p = dst.read(dst.lookup("polc", {"elevation_deg": ELEV}).key)
    h = p.datasets["H"]
    datasets = {**p.datasets, "H": Dataset(seed_form_h, h.units, h.dims)}
    dst.write(dataclasses.replace(p, datasets=datasets, provenance={}))
    report = validate(mini_cfg, dst, ELEV, seed=0, steps=200)
    assert not report.passed
    assert "ho_worst_mode_sensitivity_peak" in {c.name for c in report.failed}
