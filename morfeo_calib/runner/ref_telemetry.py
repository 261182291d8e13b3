"""Ref-loop telemetry from the runner: one short observation's converged modal offsets
``r(k)`` as the :class:`~morfeo_calib.ncpa.telemetry.Observation` that ``ncpa update
--telemetry`` reads (layout in :mod:`morfeo_calib.ncpa.telemetry`; written by
:func:`~morfeo_calib.ncpa.telemetry.write_telemetry`).

One observation (:func:`record_observation`): the runner's truth carries the
configuration's NCPA at the condition ``cond`` (:func:`~morfeo_calib.runner.ncpa_truth.
ncpa_geometric_bias`: the LGS-path flexure at its elevation, derotation and sodium
altitude, the Ref differential NCPA at the rotated asterism), the HO loop starts from an
``ncpa_preset`` (its HO modal offsets, its Ref slope offsets subtracted from the Ref WFS,
as the RTC does at acquisition) and the Ref loop runs from there. A *sodium transient*
(the sodium profile's centroid biases, which the LGS see and the science path does not) is
an extra pupil-plane aberration of the LGS path, Zernike coefficients [m RMS] on the LUT
basis per HO frame, added to every LGS frame through ``run_loop(lgs_disturbance=…)``.

Recorded at every Ref cycle (:attr:`~morfeo_calib.runner.truth_loop.TruthProducts.
observer`): the time [s] of the HO frame from which the offset applies, the **total**
modal offset of the HO loop ``r = preset + Ref integrator`` [m, DM modes stacked in
configuration order] (the telemetry's ``modal_offsets``), the condition (constant over a
short observation) and ``converged`` from ``settle_frames`` on.

Time scale: the runner's observations are a few seconds long, so the Ref loop runs sped
up (:func:`fast_ref_products`: its gain × ``speedup``, a gain ramp over 10 cycles) for
several of its time constants ``1/(g f)`` to fit in; the telemetry's times are the
runner's. Noise off and frozen atmosphere by default, as in :mod:`~morfeo_calib.runner.
ncpa_truth`: the static turbulence residual seen by the Ref WFS is then printed into the
offsets once per observation (a zero-mean error over observations of different seeds).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from morfeo_calib.modes.zernike import zernike_basis
from morfeo_calib.ncpa.model import basis_noll
from morfeo_calib.ncpa.telemetry import Observation
from morfeo_calib.runner.ncpa_truth import (
    NCPACondition,
    ncpa_geometric_bias,
    preset_controls,
    with_ref_gain,
)


def fast_ref_products(products, speedup: float, ramp_cycles: int = 10):
    """``products`` with the Ref integrator's gain × ``speedup`` and a linear gain ramp
    over ``ramp_cycles`` Ref cycles (module docstring)."""
    spec = products.truth.controller
    fast = with_ref_gain(products, speedup * float(np.sum(spec.num)))
    ramp = np.linspace(0.0, 1.0, ramp_cycles + 1)
    ctl = dataclasses.replace(fast.truth.controller, gain_ramp=ramp)
    return dataclasses.replace(fast, truth=dataclasses.replace(fast.truth, controller=ctl))


def lgs_zernike_slopes(pm, basis) -> np.ndarray:
    """``G[lgs slope, k]`` [rad per m RMS]: the runner's LGS slopes (config order) of a
    unit pupil-plane Zernike ``basis[k]`` (its own Shack-Hartmann sampling)."""
    r = 0.5 * pm.cfg.telescope.diameter_m
    cols = []
    for s in pm.wfs:
        if s.kind == "lgs":
            smp = s.sampling
            cols.append(smp.slopes(zernike_basis(list(basis), smp.x, smp.y, r)))
    return np.vstack(cols)


def record_observation(
    cfg,
    products,
    cond: NCPACondition,
    *,
    name: str,
    steps: int,
    settle_frames: int,
    preset=None,
    sodium_transient: np.ndarray | None = None,
    seed: int = 0,
    noise: bool = False,
    frozen: bool = True,
) -> Observation:
    """Run one observation on the runner and return its Ref telemetry (module docstring).

    ``products``: :class:`~morfeo_calib.runner.loop.LoopProducts` with the Ref loop (its
    time scale already chosen, e.g. :func:`fast_ref_products`); ``preset``: an
    ``ncpa_preset`` product or ``None`` (the Ref loop then starts from zero);
    ``sodium_transient``: LGS-path Zernike coefficients [m] on the LUT basis, one row per
    HO frame ``(steps, n_basis)`` or one row for the whole run.
    """
    from morfeo_calib.runner.loop import run_loop
    from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions

    if products.truth is None:
        raise ValueError("the products hold no Ref loop (ref patterns of multirate_lut)")
    if not 0 <= settle_frames < steps:
        raise ValueError(f"settle_frames {settle_frames} must lie in [0, steps={steps})")
    rate = products.ho.rate_hz
    opt = RunnerOptions(duration_s=steps / rate, noise=noise)
    pm = PhysicalModel(cfg, zenith_angle_deg=90.0 - cond.elevation_deg, seed=seed, options=opt)
    bias = ncpa_geometric_bias(pm, cond)
    n_modes = int(sum(m.shape[1] for m in products.m2c.values()))
    if preset is None:
        r0, corr = np.zeros(n_modes), np.zeros(pm.n_slopes)
    else:
        r0, corr = preset_controls(pm, preset)
    disturbance = None
    if sodium_transient is not None:
        basis = basis_noll(cfg.ncpa)
        c = np.atleast_2d(np.asarray(sodium_transient, dtype=float))
        if c.shape[1] != len(basis) or c.shape[0] not in (1, steps):
            raise ValueError(
                f"sodium_transient of shape {c.shape}: (1 or steps={steps}, {len(basis)})"
            )
        s = c @ lgs_zernike_slopes(pm, basis).T  # (1 or steps, n_lgs_slopes)

        def disturbance(k):
            return s[min(k, s.shape[0] - 1)]

    frames, offsets = [], []

    def observer(frame, r):
        frames.append(int(frame))
        offsets.append(np.array(r, dtype=float))

    recorded = dataclasses.replace(
        products, truth=dataclasses.replace(products.truth, observer=observer)
    )
    result = run_loop(
        pm,
        recorded,
        steps,
        frozen=frozen,
        truth_loop=True,
        geometric_bias=bias + corr,
        modal_offset=r0 if preset is not None else None,
        lgs_disturbance=disturbance,
    )
    if result.diverged or not frames:
        raise RuntimeError(f"observation {name}: the loop diverged or no Ref cycle ran")
    k = np.asarray(frames)
    n = k.size
    return Observation(
        name=name,
        time_s=k / rate,
        modal_offsets=np.asarray(offsets) + r0[None, :],
        elevation_deg=np.full(n, float(cond.elevation_deg)),
        derotation_deg=np.full(n, float(cond.derotation_deg) % 360.0),
        sodium_altitude_m=np.full(n, float(cond.sodium_altitude_m)),
        converged=k >= settle_frames,
        dm_modes={d.name: int(products.m2c[d.name].shape[1]) for d in cfg.dms},
    )
