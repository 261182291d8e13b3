"""The gate's algebraic checks: pure functions against analytic truths."""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.config.models import IIRFilter, Integrator
from morfeo_calib.control.adapters import from_controller
from morfeo_calib.runner.algebraic_checks import (
    Filter,
    ProductSet,
    closed_loop_radius,
    controller_response,
    filter_response,
    lo_closure_error,
    mc_factor_error,
    polc_h_error,
    ramp_error,
    ref_gain_and_sign,
    response_error,
    spectral_norm,
    ttf_basis,
    ttf_leak,
)
from morfeo_calib.runner.checks import check


def test_closed_loop_radius_of_an_integrator_matches_the_analytic_roots():
    # plant z^-1: z − 1 + g = 0 → radius |1 − g|
    for g in (0.1, 0.5, 1.5):
        assert closed_loop_radius([g], [1.0, -1.0], 1.0) == pytest.approx(abs(1 - g))
    # plant z^-2: z² − z + g = 0; complex pair of modulus √g for g > 1/4: limit g = 1
    assert closed_loop_radius([0.99], [1.0, -1.0], 2.0) == pytest.approx(math.sqrt(0.99))
    assert closed_loop_radius([1.01], [1.0, -1.0], 2.0) > 1.0
    # plant z^-3: the classic limit g = 2 sin(π/(2(2·3 − 1))) = 0.618
    g_max = 2 * math.sin(math.pi / 10)
    assert closed_loop_radius([0.99 * g_max], [1.0, -1.0], 3.0) < 1.0
    assert closed_loop_radius([1.01 * g_max], [1.0, -1.0], 3.0) > 1.0
    # a fractional delay is interpolated as the runner's delay line applies it, never
    # rounded: z^−1.5 = (z⁻¹ + z⁻²)/2 → z² − (1 − g/2) z + g/2 = 0
    for g in (0.5, 1.2):
        want = max(abs(np.roots([1.0, g / 2 - 1.0, g / 2])))
        assert closed_loop_radius([g], [1.0, -1.0], 1.5) == pytest.approx(want)


@pytest.mark.parametrize(
    "controller",
    [
        Integrator(gain=0.3),
        Integrator(gain=0.4, leak=0.98),
        IIRFilter(gain=0.4),
        IIRFilter(gain=0.2, zeros=(0.5,), poles=(1.0, 0.9)),
    ],  # fmt: skip
)
def test_config_controller_response_matches_the_pipelines_num_den(controller):
    tf = from_controller(controller)
    f = Filter(np.asarray(tf.num), np.asarray(tf.den), np.ones(1), 500.0, 2.0)
    assert response_error(f, controller) < 1e-12
    z = np.exp(1j * np.linspace(0.1, 3.0, 7))
    np.testing.assert_allclose(filter_response(tf.num, tf.den, z),
                               controller_response(controller, z), rtol=1e-12)  # fmt: skip
    scaled = Filter(1.1 * np.asarray(tf.num), np.asarray(tf.den), np.ones(1), 500.0, 2.0)
    assert response_error(scaled, controller) == pytest.approx(0.1, rel=1e-9)


def test_ramp_error():
    assert ramp_error(np.linspace(0, 1, 11)) == 0.0
    assert ramp_error(3 * np.linspace(0, 1, 11)) == pytest.approx(2.0)
    assert ramp_error(np.array([0.0, 0.5])) == pytest.approx(0.5)
    assert ramp_error(np.array([-0.2, 1.0])) == pytest.approx(0.2)


def _centroids(n, seed=0):
    return np.random.default_rng(seed).uniform(-4, 4, size=(n, 2))


def test_ttf_basis_is_orthonormal_and_spans_the_signatures():
    cents = [_centroids(20, 1), _centroids(12, 2)]
    u = ttf_basis(cents)
    assert u.shape == (64, 6)
    np.testing.assert_allclose(u.T @ u, np.eye(6), atol=1e-12)
    c = cents[0]
    focus = np.concatenate([c[:, 0], c[:, 1], np.zeros(24)])
    np.testing.assert_allclose(focus - u @ (u.T @ focus), 0.0, atol=1e-12)


def test_mc_factor_and_h_errors():
    rng = np.random.default_rng(3)
    u = ttf_basis([_centroids(20, 4)])
    r, p = rng.standard_normal((15, 40)), rng.standard_normal((10, 15))
    pi = np.eye(10) + 0.01 * rng.standard_normal((10, 10))
    pr = pi @ p @ r
    mc = pr - (pr @ u) @ u.T
    assert mc_factor_error(mc, r, p, pi, u) < 1e-14
    assert mc_factor_error(pr, r, p, pi, u) > 0.05  # F_TTF left out
    assert mc_factor_error(mc, r, p, None, u) > 1e-3  # Π left out
    d = rng.standard_normal((40, 10))
    h = np.eye(10) - mc @ d
    assert polc_h_error(h, mc, d) < 1e-14
    assert polc_h_error(np.eye(10) - pr @ d, mc, d) > 0.05
    # Mc is blind to the signatures; P R is not
    assert ttf_leak(mc, u) < 1e-14 and ttf_leak(pr, u) > 1e-2
    assert spectral_norm(mc) == pytest.approx(np.linalg.norm(mc, 2), rel=1e-10)


def test_lut_closure_and_ref_gain_and_sign():
    rng = np.random.default_rng(5)
    d = rng.standard_normal((12, 4))
    r = np.linalg.pinv(d)
    assert lo_closure_error(r, d, [0, 1, 2, 3]) < 1e-12
    assert lo_closure_error(r[[1, 0, 2, 3]], d, [0, 1, 2, 3]) == pytest.approx(1.0, abs=1e-9)
    assert lo_closure_error(3 * r, d, [0, 1]) == pytest.approx(2.0)
    gain, sign = ref_gain_and_sign(r, d, [0, 1, 2, 3])
    assert gain < 1e-12 and sign == pytest.approx(1.0)
    gain, sign = ref_gain_and_sign(-r, d, [0, 1, 2, 3])
    assert gain == pytest.approx(2.0) and sign == pytest.approx(-1.0)


def test_check_margins():
    c = check("x", 0.3, 0.5, "<=")
    assert c.passed and c.margin == pytest.approx(0.2) and c.relative_margin == pytest.approx(0.4)
    c = check("y", 0.3, 0.5, ">=")
    assert not c.passed and c.margin == pytest.approx(-0.2)
    assert not check("z", math.nan, 1.0, "<=").passed
    assert check("w", math.inf, 1.0, "<=").margin == -math.inf


def test_product_set_loop_fields_come_together():
    z = np.zeros((1, 1))
    base = dict(mc=z, h=None, d_dm=z, r=z, p=z, pi=None, lgs_centroids={}, m2c={}, filters={})
    lo = {"lo_matrices": {(True,): z}, "lo_observed": {(True,): (0,)}, "lo_combiner": {"DM": z}}
    ref = {"ref_matrices": {(True,): z}, "ref_observed": {(True,): (0,)}, "ref_to_dm": z}
    ProductSet(**base)
    ProductSet(**base, **lo, **ref)
    for group in (lo, ref):
        for missing in group:
            partial = {k: v for k, v in group.items() if k != missing}
            with pytest.raises(ValueError, match="together"):
                ProductSet(**base, **partial)


def test_without_factors_keeps_shapes_and_drops_memory():
    from morfeo_calib.runner.algebraic_checks import ProductSet, without_factors

    r = np.ones((30, 40), dtype=np.float32)
    p = np.ones((5, 30))
    ps = ProductSet(mc=np.ones((5, 40)), h=None, d_dm=np.ones((40, 5)), r=r, p=p, pi=None,
                    lgs_centroids={}, m2c={}, filters={})  # fmt: skip
    light = without_factors(ps)
    assert light.r.shape == r.shape and light.r.dtype == np.float32
    assert light.p.shape == p.shape and light.r.strides == (0, 0) and light.p.strides == (0, 0)
