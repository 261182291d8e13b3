"""A single-layer, on-axis, noise-free closed loop on the runner reaches the DM fitting
error within stated bounds.

Case: ``mini`` with one turbulent layer at the ground (Cn² fraction 1, r0 = 0.143 m at
500 nm along the line of sight at 30° zenith angle, L0 = 25 m) and M4 (pitch d = 0.8 m,
Gaussian influence functions of coupling c = 0.3, 96 actuators) conjugated to the ground
too, so that every LGS WFS and the on-axis science direction see the same pupil (h = 0:
no cone, no shift); DM2 and DM1 stay flat. d/r0 = 5.61, (d/r0)^(5/3) = 17.7. Phases in
rad at the reference wavelength, WFEs as variances [rad²] over the pupil, piston removed.

**Theory.** The least-squares fit of a lattice of influence functions g to a stationary
phase of PSD W leaves, per spatial frequency f, the fraction ``1 − F(f)`` of W, with
``F(f) = |G(f)|² / Σ_k |G(f + k/d)|²`` (k over the integer lattice: the DM space holds
one combination of each family of aliased frequencies; G the influence function's
Fourier transform, ``exp(−π² d² f² / ln(1/c))`` for a Gaussian, separable in x and y). So

    σ²_fit = ∫ W(f) (1 − F(f)) d²f = a_F (d/r0)^(5/3).

For Kolmogorov turbulence a sharp cut-off at the square Brillouin zone |fx|, |fy| < 1/(2d)
gives a_F = 0.232 (0.273 for a circular one); the Gaussian of coupling 0.3 gives 0.240,
and with the runner's own spectrum (its von Kármán PSD with L0 = 25 m, up to the
Nyquist frequency of its 0.05 m screen pixel) :func:`theoretical_fitting_coefficient`
gives **a_F = 0.236**: within the usual 0.23–0.28 for continuous face-sheet DMs.

**Measured fitting coefficient** (:func:`test_fitting_coefficient_on_the_runner_grid`):
the runner's own screens (``phase_screen``, 0.05 m pixel) read at the science pupil
samples (80 × 80 over 8 m, which fall on screen pixels), least-squares fit of M4's
influence functions (the runner's ``GaussianDM``) on those samples: a_F = 0.219 ± 0.003
over the test's 72 pupils (0.216 ± 0.002 over 144), 0.93 (0.91) of the theory. The
deficit is the finite pupil: 96 actuators act on the 8 m pupil, 1.39 per d² of
illuminated area, where the infinite lattice has one; on larger pupils of the same
geometry the ratio tends to 1 (0.235 at 16 m, 1.16 per d²; 0.242 ± 0.002 at 24 m, 1.10
per d²). Bounds: 0.85 ≤ a_F,measured / a_F,theory ≤ 1.03.

**Closed loop** (:func:`test_closed_loop_reaches_the_fitting_error`): the runner's loop
(``run_loop``, integrator law) with a zonal least-squares reconstructor of the six LGS
WFS to M4's actuators, the pseudo-inverse of the runner's own noise-free interaction
matrix (the case isolates fitting from tomography: the pipeline products filter tip-tilt,
focus and plate scale out of the LGS slopes and control 70 M4 modes, so on axis they
would leave the uncorrected focus, not the fitting error). Gain g = 0.5, latency Δ = 2
frames at 500 Hz, wind 0.2 m/s, 80 frames of settling then 80 averaged. Bounds:

* σ²_CL ≥ σ²_LS (the least-squares fit of the same screens, at the same instants, is
  the best any M4 command can do on those samples), to 10⁻³ (the loop evaluates the DM
  through a pitch/32 grid, ``DMGridSampler``);
* σ²_CL ≤ σ²_static · 1.02 + σ²_temp. σ²_static is what the loop converges to on a frozen
  screen, computable from the operators: the command −R·s(φ) of the reconstructor R on
  the slopes of the atmosphere φ, i.e. fitting plus the SH aliasing of the uncorrectable
  part. The temporal error of an integrator tracking a frozen flow of speed v is bounded
  by the structure function at the lag τ = (Δ + 1/g)/f (a conservative lag: the
  steady-state lag of a type-1 loop on a ramp is 1/g frames): σ²_temp ≤ 6.88 (v τ /
  r0)^(5/3) = 0.004 rad², 0.1 % of σ²_LS;
* aliasing: 1.05 ≤ σ²_static / σ²_LS ≤ 1.6 (a Shack–Hartmann with subapertures of the
  actuator pitch aliases a fraction of the order of a third of the fitting variance).

Measured (seed 3): σ²_LS = 3.66 rad² (a_F of this realisation 0.207), σ²_CL = 4.82 rad²,
σ²_CL/σ²_LS = 1.320, σ²_CL/σ²_static = 1.000 (−0.01 %), open loop 372 rad²; the closed
loop against the theory's fitting error: σ²_CL / (a_F (d/r0)^(5/3)) = 1.15.

Runtime 4–7 s on 2 shared cores (1 s, 2–3 s and < 0.1 s for the three tests).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.config import parse_config
from morfeo_calib.runner.loop import ControllerSpec, LoopProducts, run_loop
from morfeo_calib.runner.phase_screens import (
    atmosphere_layers,
    phase_screen,
    reference_wavelength_m,
    screen_pixel_m,
    von_karman_psd,
)
from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions
from morfeo_calib.runner.propagation import config_dms
from morfeo_calib.runner.science import SciencePupil
from tests.conftest import MINI, mutated_yaml

WIND_M_S = 0.2
RATE_HZ = 500.0
GAIN = 0.5
DELAY_FRAMES = 2
STEPS = 160
SETTLE = 80


def single_layer_config(wind_m_s: float = WIND_M_S):
    """mini with one ground layer and M4 conjugated to the ground (module docstring)."""

    def mutate(d):
        d["atmosphere"].update(
            heights_m=[0.0],
            cn2_fractions=[1.0],
            wind_speed_m_s=[wind_m_s],
            wind_direction_deg=[30.0],
        )
        d["dms"][0]["conjugation_m"] = 0.0

    return parse_config(mutated_yaml(MINI, mutate), "mini-single-layer.yaml")


def _gaussian_fit_fraction(f_d: np.ndarray, coupling: float, orders: int = 6) -> np.ndarray:
    """Per axis, ``|G(f)|² / Σ_k |G(f + k/d)|²`` at ``f_d = f·d`` (module docstring)."""
    a = 2.0 * math.pi**2 / math.log(1.0 / coupling)  # |G|² = exp(−a (f d)²)
    e = np.stack([-a * (f_d + k) ** 2 for k in range(-orders, orders + 1)])
    top = e.max(axis=0)
    return np.exp(-a * f_d**2 - top) / np.exp(e - top).sum(axis=0)


def theoretical_fitting_coefficient(
    pitch_m: float, coupling: float, r0_m: float, outer_scale_m: float, pixel_m: float, n: int
) -> float:
    """a_F = ∫ W (1 − F) d²f / (d/r0)^(5/3) over the n × n FFT lattice of ``pixel_m``.

    W is the runner's von Kármán PSD [rad² m²], so the band is the screens' own (up to
    the Nyquist frequency 1/(2·pixel)), without its zero-frequency term; F the Gaussian
    lattice's fitted fraction.
    """
    f = np.fft.fftfreq(n, pixel_m)
    fx = _gaussian_fit_fraction(f * pitch_m, coupling)
    w = von_karman_psd(np.hypot(f[None, :], f[:, None]), r0_m, outer_scale_m)
    w[0, 0] = 0.0  # piston: the screens have none, the fit removes it
    df = 1.0 / (n * pixel_m)
    return float(np.sum(w * (1.0 - fx[None, :] * fx[:, None])) * df * df) / (
        (pitch_m / r0_m) ** (5.0 / 3.0)
    )


def _fit_basis(dm, pupil: SciencePupil) -> np.ndarray:
    """Orthonormal basis (n_points, 1 + n_act) of piston and the DM's influence functions."""
    a = np.column_stack([np.ones(pupil.n_points), dm.influence(pupil.x, pupil.y)])
    q, _ = np.linalg.qr(a)
    return q


def test_theory_coefficient_limits():
    # A very wide influence function fits the square Brillouin zone exactly: a_F → 0.232
    # (Kolmogorov: L0 → ∞); the configured coupling is within the 0.23–0.28 range.
    sharp = theoretical_fitting_coefficient(1.0, 0.95, 1.0, 1e9, 1.0 / 24, 576)
    assert sharp == pytest.approx(0.2316, abs=0.002)
    a = theoretical_fitting_coefficient(1.0, 0.3, 1.0, 1e9, 1.0 / 24, 576)
    assert a == pytest.approx(0.2396, abs=0.002)
    assert 0.23 <= a <= 0.28


def test_fitting_coefficient_on_the_runner_grid():
    cfg = single_layer_config()
    pixel = screen_pixel_m(cfg, RunnerOptions().oversampling)
    r0 = atmosphere_layers(cfg)[0].r0_m
    l0 = cfg.atmosphere.outer_scale_m
    m4 = config_dms(cfg)[0]
    pupil = SciencePupil(cfg)
    q = _fit_basis(m4, pupil)
    # The science samples (0.1 m) fall on screen pixels (0.05 m): read them by index.
    ix = np.round((pupil.x - pupil.x.min()) / pixel).astype(int)
    iy = np.round((pupil.y - pupil.y.min()) / pixel).astype(int)
    assert np.allclose(pupil.x.min() + ix * pixel, pupil.x, atol=1e-9)
    span = int(ix.max()) + 1
    n = 1024
    rng = np.random.default_rng(0)
    var = []
    for _ in range(2):
        screen = phase_screen(n, pixel, r0, l0, rng, subharmonic_levels=0)  # rad
        for a in range(0, n - span, span + 2):
            for b in range(0, n - span, span + 2):
                ph = screen[iy + a, ix + b]
                res = ph - q @ (q.T @ ph)  # piston and M4 fit removed
                var.append(float(np.mean(res**2)))
    norm = (m4.pitch_m / r0) ** (5.0 / 3.0)
    measured = np.asarray(var) / norm
    a_meas = float(measured.mean())
    err = float(measured.std(ddof=1) / math.sqrt(measured.size))
    a_th = theoretical_fitting_coefficient(m4.pitch_m, m4.coupling, r0, l0, pixel, n)
    assert len(var) == 72
    assert a_th == pytest.approx(0.236, abs=0.002)
    assert err < 0.01
    assert 0.85 <= a_meas / a_th <= 1.03, (a_meas, err, a_th)


def _zonal_products(pm: PhysicalModel) -> tuple[LoopProducts, np.ndarray, np.ndarray]:
    """Integrator products: the pseudo-inverse of the runner's LGS → M4 interaction."""
    lgs = [s.name for s in pm.wfs if s.kind == "lgs"]
    rows = np.concatenate(
        [np.arange(pm.slope_slices[n].start, pm.slope_slices[n].stop) for n in lgs]
    )
    cols = pm.command_slices["M4"]
    d = pm.dm_to_slopes[rows][:, cols]
    r = np.linalg.pinv(d, rcond=1e-2)
    m2c = {
        dm.name: np.eye(dm.n_actuators) if dm.name == "M4" else np.zeros((dm.n_actuators, 0))
        for dm in pm.dms
    }
    ho = ControllerSpec(
        num=np.array([GAIN]),
        den=np.array([1.0, -1.0]),
        delay_frames=float(DELAY_FRAMES),
        gain_ramp=np.array([]),
        rate_hz=RATE_HZ,
    )
    return LoopProducts(mc=r, m2c=m2c, ho=ho, law="integrator"), r, rows


def test_closed_loop_reaches_the_fitting_error():
    cfg = single_layer_config()
    opts = RunnerOptions(noise=False, duration_s=STEPS / RATE_HZ, field_step_arcsec=100.0)
    pm = PhysicalModel(cfg, seed=3, options=opts)
    products, r, rows = _zonal_products(pm)
    result = run_loop(
        pm, products, STEPS, settle_frames=SETTLE, science_every=4, ngs_tip_tilt=False
    )
    assert not result.diverged
    on_axis = int(np.flatnonzero(np.hypot(*pm.directions.theta.T) < 1e-12)[0])
    k = 2.0 * math.pi / reference_wavelength_m(cfg)  # rad per m of OPD
    cl = float((result.wfe_nm[on_axis] * 1e-9 * k) ** 2)

    # The bounds, at the loop's own science instants.
    q = _fit_basis(pm.dms[0], pm.science_pupil)
    cols = pm.command_slices["M4"]
    ls, static = [], []
    for t in result.time_s:
        opd = pm.science_opd(t)[on_axis]
        ls.append(float(np.var(opd - q @ (q.T @ opd))) * k**2)
        c = np.zeros(pm.n_commands)
        c[cols] = -r @ pm.geometric_slopes(t)[rows]
        static.append(float(np.var(pm.science_opd(t, c)[on_axis])) * k**2)
    ls, static = float(np.mean(ls)), float(np.mean(static))

    layer = pm.layers[0]
    d = pm.dms[0].pitch_m
    tau = (DELAY_FRAMES + 1.0 / GAIN) / RATE_HZ
    temporal = 6.88 * (layer.wind_speed_m_s * tau / layer.r0_m) ** (5.0 / 3.0)
    assert temporal < 0.002 * ls  # the slow wind makes it negligible

    assert cl >= (1.0 - 1e-3) * ls, (cl, ls)
    assert cl <= 1.02 * static + temporal, (cl, static, temporal)
    assert 1.05 <= static / ls <= 1.6, (static, ls)
    a_th = theoretical_fitting_coefficient(
        d, pm.dms[0].coupling, layer.r0_m, cfg.atmosphere.outer_scale_m, pm.pixel_m, 1024
    )
    fit_theory = a_th * (d / layer.r0_m) ** (5.0 / 3.0)
    # Chain of the two bounds: 0.85 ≤ σ²_LS / σ²_fit,theory (finite pupil; a single
    # realisation spreads ±12 % around it) and σ²_CL / σ²_LS ≤ 1.6.
    assert 0.7 <= cl / fit_theory <= 1.03 * 1.6, (cl, fit_theory)
    open_loop = float((result.open_loop_wfe_nm[on_axis] * 1e-9 * k) ** 2)
    assert cl < 0.03 * open_loop
