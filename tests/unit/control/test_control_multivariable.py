"""The multivariable loop analysis (control/multivariable.py), the noise variance gain and
the one delay rule (transfer.delay_taps, filters.DelayLine), against independent truths."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import lfilter

from morfeo_calib.control.analysis import (
    closed_loop_poles,
    noise_transfer,
    noise_variance_gain,
    sensitivity_peak,
)
from morfeo_calib.control.filters import DelayLine, DiscreteFilter
from morfeo_calib.control.multivariable import (
    analyze_loop_matrix,
    analyze_modes,
    loop_matrix,
    mode_sensitivity_peak,
    scalar_identity,
)
from morfeo_calib.control.transfer import (
    complementary_equivalent,
    delay,
    delay_taps,
    iir,
    integrator,
)

SEED_TT = iir(0.4, (0.85, 0.45), (1.0, 0.995))


# ------------------------------------------------------------------ per-mode analysis


@pytest.mark.parametrize(
    ("ctrl", "d"), [(integrator(0.25), 3), (SEED_TT, 2), (integrator(0.3), 2.5)]
)
@pytest.mark.parametrize("lam", [1.0, 0.76, 1.27])
def test_a_real_loop_gain_is_a_gain_scale_of_the_scalar_analysis(ctrl, d, lam):
    peak, stable = mode_sensitivity_peak(ctrl, d, lam)
    assert stable
    assert peak == pytest.approx(sensitivity_peak(ctrl, d, gain_scale=lam), rel=1e-9)


def test_unit_loop_matrix_is_the_scalar_analysis():
    a = analyze_loop_matrix(integrator(0.25), 3, np.eye(40))
    assert a.worst_sensitivity_peak == pytest.approx(1.8383, abs=1e-4)
    assert a.worst_sensitivity_peak == a.scalar_sensitivity_peak
    assert a.n_unstable == 0 and a.eigenvector_condition == pytest.approx(1.0)


def test_scalar_identity_within_the_merge_tolerance_only():
    rng = np.random.default_rng(3)
    e = rng.standard_normal((30, 30))
    assert scalar_identity(0.7 * np.eye(30)) == pytest.approx(0.7)
    assert scalar_identity(np.eye(30) + 1e-12 * e / np.linalg.norm(e)) == pytest.approx(1.0)
    assert scalar_identity(np.eye(30) + 1e-6 * e / np.linalg.norm(e)) is None
    assert scalar_identity(np.diag(np.linspace(0.9, 1.1, 30))) is None
    assert scalar_identity(np.zeros((0, 0))) is None


def test_polc_loop_matrix_skips_the_eigendecomposition_and_agrees_with_it(monkeypatch):
    """H = I − Mc D makes the POLC loop matrix the identity to rounding: analysed as one
    loop gain (Bauer–Fike), with the figures of the eigendecomposition route."""
    rng = np.random.default_rng(4)
    mc, d = rng.standard_normal((25, 60)), rng.standard_normal((60, 25))
    m = loop_matrix("polc", mc, d, np.eye(25) - mc @ d)
    ctrl = integrator(0.3)
    via_eig = analyze_modes(ctrl, 2, np.linalg.eigvals(m))

    def no_eig(*_a, **_k):
        raise AssertionError("eigendecomposition of a scalar loop matrix")

    monkeypatch.setattr(np.linalg, "eig", no_eig)
    a = analyze_loop_matrix(ctrl, 2, m)
    assert a.loop_gains.size == 25 and a.eigenvector_condition == 1.0
    assert a.worst_sensitivity_peak == pytest.approx(via_eig.worst_sensitivity_peak, rel=1e-9)
    assert a.worst_sensitivity_peak == pytest.approx(a.scalar_sensitivity_peak, rel=1e-9)
    assert a.n_unstable == via_eig.n_unstable == 0


def test_complex_loop_gain_stability_matches_a_time_domain_run():
    """M = ρ·rotation(θ): eigenvalues ρ e^{±jθ}. The per-mode verdict must agree with a
    2-channel time-domain closed loop e = −M·z^{-d}·m, m = C e."""
    ctrl, d = integrator(0.25), 3

    def grows(m: np.ndarray) -> bool:
        c = DiscreteFilter(ctrl, n_modes=2)
        line = DelayLine(d, 2)
        applied = np.zeros(2)
        for k in range(6000):
            e = (np.array([1.0, 0.0]) if k == 0 else 0.0) - m @ applied
            applied = line.push(c.step(e))
            if np.linalg.norm(applied) > 1e3:
                return True
        return bool(np.linalg.norm(applied) > 1e-3)

    for theta in (0.2, 1.2, 2.0):
        m = 0.9 * np.array(
            [[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]]
        )
        a = analyze_loop_matrix(ctrl, d, m)
        assert (a.n_unstable > 0) == grows(m), theta
    # θ = 2 rad: Re λ < 0, the integrator pushes the mode away
    rot = np.array([[math.cos(2), -math.sin(2)], [math.sin(2), math.cos(2)]])
    assert analyze_loop_matrix(ctrl, d, 0.9 * rot).n_unstable == 2


def test_unseen_and_negative_modes_are_unstable_with_an_integrator():
    a = analyze_modes(integrator(0.25), 3, np.array([1.0, 0.0, -3.5e-3 + 3e-3j, -3.5e-3 - 3e-3j]))
    assert a.n_unstable == 3
    assert math.isinf(a.worst_sensitivity_peak)
    d = a.to_dict()
    assert d["n_unstable"] == 3 and d["worst_sensitivity_peak"] is None
    # modes are sorted: the result does not depend on the order of eig's output
    b = analyze_modes(integrator(0.25), 3, np.array([-3.5e-3 - 3e-3j, 0.0, 1.0, -3.5e-3 + 3e-3j]))
    np.testing.assert_array_equal(a.loop_gains, b.loop_gains)


def test_loop_matrix_of_each_law():
    rng = np.random.default_rng(0)
    mc, d = rng.normal(size=(5, 12)), rng.normal(size=(12, 5))
    np.testing.assert_allclose(loop_matrix("integrator", mc, d), mc @ d)
    np.testing.assert_allclose(
        loop_matrix("polc", mc, d, np.eye(5) - mc @ d), np.eye(5), atol=1e-12
    )
    with pytest.raises(ValueError, match="H of shape"):
        loop_matrix("polc", mc, d)
    with pytest.raises(ValueError, match="unknown"):
        loop_matrix("lqg", mc, d)


# ------------------------------------------------------------------ noise variance gain


@pytest.mark.parametrize("g", [0.1, 0.5, 1.2])
def test_noise_variance_gain_of_the_one_frame_integrator_is_g_over_2_minus_g(g):
    # N = g z^-1 / (1 − (1 − g) z^-1): n_k = g (1 − g)^(k−1), Σ n_k² = g / (2 − g)
    assert noise_variance_gain(integrator(g), 1) == pytest.approx(g / (2 - g), rel=1e-10)


@pytest.mark.parametrize(
    ("ctrl", "d"), [(SEED_TT, 2), (integrator(0.25), 3), (integrator(0.3), 2.5)]
)
def test_noise_variance_gain_is_the_impulse_response_energy(ctrl, d):
    n = noise_transfer(ctrl, d)
    imp = np.zeros(20000)
    imp[0] = 1.0
    h = lfilter(n.num, n.den, imp)
    assert noise_variance_gain(ctrl, d) == pytest.approx(float(np.sum(h**2)), rel=1e-8)
    assert math.isinf(noise_variance_gain(integrator(1.5), 3))


# ------------------------------------------------------------------ complementary filter


def test_complementary_equivalent_adds_the_offset_integrator():
    tf = complementary_equivalent(SEED_TT, 0.02)
    # C_f (1 + g/(1 − z^-1)) evaluated directly
    z = np.exp(1j * np.linspace(0.01, 3.0, 7))
    np.testing.assert_allclose(tf(z), SEED_TT(z) * (1 + 0.02 / (1 - 1 / z)), rtol=1e-9)
    # the figures: IIR alone 1.442; with g_track 0.02 above it; d = 3 above 2
    assert sensitivity_peak(SEED_TT, 2) == pytest.approx(1.442, abs=1e-3)
    assert 1.442 < sensitivity_peak(tf, 2) < 1.46
    assert sensitivity_peak(tf, 3) > 2.0


# ------------------------------------------------------------------ the one delay rule


@pytest.mark.parametrize("d", [1, 2, 3, 2.5, 3.5, 1.25, 2.999999999999])
def test_delay_line_is_the_analysis_plant(d):
    """What acts during frame k + 1 is the plant z^-d of the analysis applied to c."""
    rng = np.random.default_rng(3)
    c = rng.normal(size=(50, 2))
    line = DelayLine(d, 2)
    acting = np.array([np.zeros(2)] + [line.push(ck) for ck in c[:-1]])  # frames 0..49
    expect = lfilter(delay(d).num, [1.0], c, axis=0)
    np.testing.assert_allclose(acting, expect, atol=1e-15)
    np.testing.assert_array_equal(delay(d).num, delay_taps(d))


def test_half_frame_delays_are_interpolated_not_rounded():
    np.testing.assert_allclose(delay_taps(2.5), [0, 0, 0.5, 0.5])
    np.testing.assert_allclose(delay_taps(3.5), [0, 0, 0, 0.5, 0.5])
    # the runner's loop is the analysed loop: ‖S‖∞ of d = 2.5 is neither d = 2's nor 3's
    s = [sensitivity_peak(integrator(0.3), x) for x in (2, 2.5, 3)]
    assert s[0] < s[1] < s[2]
    with pytest.raises(ValueError, match="below one frame"):
        DelayLine(0.5, 1)


def test_closed_loop_poles_of_the_delay_line_loop():
    # one more check of the shared rule: the poles of A + B with the interpolated plant
    p = closed_loop_poles(integrator(0.3), 2.5)
    assert p.size == 3 and np.max(np.abs(p)) < 1


def test_the_control_maths_do_not_import_the_configuration():
    """config.validators imports the pure control maths: no import cycle through the
    configuration models (the adapters live in control/adapters.py)."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "import morfeo_calib.control.analysis, morfeo_calib.control.multivariable\n"
        "import morfeo_calib.control.filters, morfeo_calib.control.transfer\n"
        "print(sorted(m for m in sys.modules if m.startswith('morfeo_calib.config')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
