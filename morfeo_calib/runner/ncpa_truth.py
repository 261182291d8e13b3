"""The runner's NCPA truth: the aberrations the LGS and Ref WFS see and the science path does not.

* **LGS path**: the configuration's flexure model (``ncpa.lgs_terms``,
  :func:`lgs_coefficients`) at the true elevation, derotation angle and sodium mean
  altitude, a pupil-plane OPD common to every LGS WFS;
* **Ref path**: the differential NCPA (``ncpa.ref_terms``, :func:`ref_coefficients`) at
  each Ref NGS's position in the relay frame (sky position rotated by the asterism
  rotation).

Both models are written here from their documented form (docs/ncpa.md), independently
of the pipeline's :mod:`morfeo_calib.ncpa.model` (only the Zernike polynomials of
:mod:`morfeo_calib.modes.zernike` are shared), so the gate's ``ncpa_lut_*`` checks
(:mod:`~morfeo_calib.runner.ncpa_checks`) compare the LUT with a second implementation.

Both are static slope biases, computed with the runner's own Shack-Hartmann sampling
(:mod:`morfeo_calib.runner.sh_model`, finite differences of the OPD on its lenslet-aligned
grid; independent of ``interaction/``), added to the geometric slopes of their WFS every
frame (``run_loop(geometric_bias=…)``). The preset (an ``ncpa_preset`` product) acts as in
the RTC: its LGS modal offsets are a static modal offset of the HO loop
(``run_loop(modal_offset=…)``, the Ref integrator starting from it) and its Ref slope
offsets are subtracted from the Ref WFS slopes.

The science-path NCPA residual is the difference of the science OPD of the loop's final
DM shape between a run with the NCPA and the same run without it (noise off, frozen
atmosphere: the loops are linear, so the difference is their response to the NCPA alone),
RMS over the science pupil, averaged (RMS) over the science-field directions.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from morfeo_calib.modes.zernike import zernike_basis

_NM = 1e-9
_ARCSEC = math.pi / (180.0 * 3600.0)


@dataclass(frozen=True)
class NCPACondition:
    """True observing condition of the NCPA: elevation, derotation [deg], sodium [m]."""

    elevation_deg: float
    derotation_deg: float
    sodium_altitude_m: float
    asterism_rotation_deg: float = 0.0


def basis_noll(ncpa) -> tuple[int, ...]:
    """The Zernike basis the NCPA truth is expressed on: Noll 5 … ``ncpa.basis_max_noll``."""
    return tuple(range(5, int(ncpa.basis_max_noll) + 1))


def lgs_coefficients(
    ncpa,
    basis,
    elevation_deg: float,
    derotation_deg: float,
    sodium_altitude_m: float,
    reference_altitude_m: float,
) -> np.ndarray:
    """The runner's LGS-path NCPA truth [m RMS] on ``basis`` (Noll indices) at one
    condition, from ``ncpa.lgs_terms`` (docs/ncpa.md, "Model"): per Zernike
    ``constant + e_c cos(el) + e_s sin(el) + d_c cos(kρ) + d_s sin(kρ)
    + s (h − h₀) h₀ / (h · 1 km)`` [nm], ``h₀`` the configured sodium altitude.
    Written here from the documented model, not taken from :mod:`morfeo_calib.ncpa`."""
    el, rho = math.radians(elevation_deg), math.radians(derotation_deg)
    h, h0 = float(sodium_altitude_m), float(reference_altitude_m)
    out = np.zeros(len(basis))
    for t in ncpa.lgs_terms:
        k = t.derotation_order
        refocus = (h - h0) * h0 / (h * 1000.0)
        nm = (
            t.constant_nm
            + t.elevation_cos_nm * math.cos(el)
            + t.elevation_sin_nm * math.sin(el)
            + t.derotation_cos_nm * math.cos(k * rho)
            + t.derotation_sin_nm * math.sin(k * rho)
            + t.sodium_per_km_nm * refocus
        )
        out[list(basis).index(t.noll)] += nm * _NM
    return out


def ngs_field_positions(cfg, names, rotation_deg: float) -> np.ndarray:
    """(n, 2) relay-frame positions [rad] of the NGS ``names``: sky position (radius,
    position angle from +x towards +y) rotated by the asterism rotation."""
    stars = {s.name: s for s in cfg.ngs}
    out = []
    for n in names:
        pa = math.radians(stars[n].position_angle_deg + rotation_deg)
        r = stars[n].radius_arcsec * _ARCSEC
        out.append((r * math.cos(pa), r * math.sin(pa)))
    return np.asarray(out, dtype=float).reshape(-1, 2)


def ref_coefficients(ncpa, basis, positions_rad, technical_fov_arcsec: float) -> np.ndarray:
    """The runner's Ref differential-NCPA truth [m RMS] (n, len(basis)) at relay-frame
    ``positions_rad`` (n, 2): per Zernike ``c_x u + c_y v + c_xx u² + c_xy u v + c_yy v²``
    [nm] of ``(u, v) = (x, y)/r_tech``, ``r_tech`` half the technical field."""
    p = np.asarray(positions_rad, dtype=float).reshape(-1, 2)
    u, v = (p / (0.5 * technical_fov_arcsec * _ARCSEC)).T
    out = np.zeros((p.shape[0], len(basis)))
    for t in ncpa.ref_terms:
        poly = t.x_nm * u + t.y_nm * v + t.xx_nm * u**2 + t.xy_nm * u * v + t.yy_nm * v**2
        out[:, list(basis).index(t.noll)] += poly * _NM
    return out


def _opd_slopes(pm, wfs, coefficients, basis) -> np.ndarray:
    smp = wfs.sampling
    r = 0.5 * pm.cfg.telescope.diameter_m
    return smp.slopes(zernike_basis(list(basis), smp.x, smp.y, r) @ coefficients)


def ncpa_geometric_bias(pm, cond: NCPACondition) -> np.ndarray:
    """Slope bias [rad] of every WFS (config order, zeros on the LO WFS): LGS-path NCPA on
    the LGS WFS, the differential NCPA of its star on each Ref WFS (module docstring)."""
    cfg = pm.cfg
    basis = basis_noll(cfg.ncpa)
    lgs = lgs_coefficients(
        cfg.ncpa,
        basis,
        cond.elevation_deg,
        cond.derotation_deg,
        cond.sodium_altitude_m,
        cfg.lgs.sodium_altitude_m,
    )
    refs = [s for s in pm.wfs if s.kind == "ref"]
    pos = ngs_field_positions(cfg, [s.config.source for s in refs], cond.asterism_rotation_deg)
    ref = ref_coefficients(cfg.ncpa, basis, pos, cfg.telescope.technical_fov_arcsec)
    out = np.zeros(pm.n_slopes)
    for s in pm.wfs:
        if s.kind == "lgs":
            out[pm.slope_slices[s.name]] = _opd_slopes(pm, s, lgs, basis)
    for s, c in zip(refs, ref, strict=True):
        out[pm.slope_slices[s.name]] = _opd_slopes(pm, s, c, basis)
    return out


def preset_controls(pm, preset) -> tuple[np.ndarray, np.ndarray]:
    """(HO modal offset [m, DM modes], geometric slope correction [rad, all WFS]) of an
    ``ncpa_preset`` product: ``lgs/modal_offsets`` and minus ``ref/slope_offsets``."""
    d = preset.datasets
    corr = np.zeros(pm.n_slopes)
    for s in pm.wfs:
        key = f"ref/slope_offsets/{s.name}"
        if s.kind == "ref" and key in d:
            sl = pm.slope_slices[s.name]
            v = np.asarray(d[key].data, dtype=float)
            if v.size != sl.stop - sl.start:
                raise ValueError(
                    f"{key}: {v.size} slopes, the runner's {s.name} {sl.stop - sl.start}"
                )
            corr[sl] = -v
    return np.asarray(d["lgs/modal_offsets"].data, dtype=float), corr


def science_ncpa_rms(pm, commands: np.ndarray, reference: np.ndarray) -> float:
    """RMS [m] over the science-field directions of the RMS science OPD of the DM shape
    ``commands − reference`` (piston removed per direction)."""
    d = pm.science_opd(0.0, commands) - pm.science_opd(0.0, reference)
    d = d - d.mean(axis=1, keepdims=True)
    per_dir = np.sqrt(np.mean(d**2, axis=1))
    return float(math.sqrt(np.mean(per_dir[pm.directions.in_field] ** 2)))


def with_ref_gain(products, gain: float):
    """``products`` with the Ref integrator's gain set to ``gain`` (its ramp kept)."""
    spec = products.truth.controller
    scale = gain / float(np.sum(spec.num))
    fast = dataclasses.replace(spec, num=spec.num * scale)
    return dataclasses.replace(products, truth=dataclasses.replace(products.truth, controller=fast))


def ncpa_residuals(
    cfg,
    products,
    preset,
    cond: NCPACondition,
    *,
    zenith_angle_deg: float,
    steps: int = 300,
    ref_steps: int = 600,
    ref_speedup: float = 50.0,
) -> dict:
    """Science-path NCPA residuals [nm] (module docstring) of ``cond`` on the runner:

    * ``uncorrected``: the HO loop closed on the NCPA-biased LGS frames, no preset, no Ref;
    * ``at_preset``: with the ``preset`` (HO modal offsets, Ref slope offsets), Ref loop off;
    * ``after_ref``: with the preset and the Ref loop, sped up ``ref_speedup``× so that
      ``ref_steps`` frames cover several of its time constants (the seed's 20–30 s of
      convergence at the nominal gain are out of a test's reach);
    * ``after_ref_without_ref_offsets``: the same without the preset's Ref slope offsets
      (the Ref loop then prints the Ref path's differential NCPA on the science path).

    Noise off, frozen atmosphere, seed 0 (module docstring: the differences are linear).
    """
    from morfeo_calib.runner.loop import run_loop
    from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions

    # One model for every run: frozen screens (read at t = 0), noise off, so the runs
    # differ only in their inputs (the model's state is reset before each).
    n_max = max(steps, ref_steps if products.truth is not None else steps)
    opt = RunnerOptions(duration_s=n_max / products.ho.rate_hz, noise=False)
    pm = PhysicalModel(cfg, zenith_angle_deg=zenith_angle_deg, seed=0, options=opt)
    bias = ncpa_geometric_bias(pm, cond)
    r0, corr = preset_controls(pm, preset)
    out = {}

    def final(prods, n, truth, **kw):
        pm.reset_noise()
        pm.set_sodium_altitude_error(0.0)
        return run_loop(pm, prods, n, frozen=True, truth_loop=truth, **kw).final_commands

    ref = final(products, steps, False)
    out["uncorrected"] = science_ncpa_rms(
        pm, final(products, steps, False, geometric_bias=bias), ref
    )
    out["at_preset"] = science_ncpa_rms(
        pm, final(products, steps, False, geometric_bias=bias + corr, modal_offset=r0), ref
    )
    if products.truth is not None:
        spec = products.truth.controller
        fast = with_ref_gain(products, ref_speedup * float(np.sum(spec.num)))
        ramp = np.linspace(0.0, 1.0, 11)
        fast = dataclasses.replace(
            fast,
            truth=dataclasses.replace(
                fast.truth, controller=dataclasses.replace(fast.truth.controller, gain_ramp=ramp)
            ),
        )
        ref_f = final(fast, ref_steps, True)
        out["after_ref"] = science_ncpa_rms(
            pm, final(fast, ref_steps, True, geometric_bias=bias + corr, modal_offset=r0), ref_f
        )
        out["after_ref_without_ref_offsets"] = science_ncpa_rms(
            pm, final(fast, ref_steps, True, geometric_bias=bias, modal_offset=r0), ref_f
        )
    return {k: v / 1e-9 for k, v in out.items()}
