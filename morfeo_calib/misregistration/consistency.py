"""Cross-pair consistency of SPRINT pair estimates: a label that does not fit is named.

Every (WFS, DM) pair sees the same DM; the MCAO combination
(:func:`~morfeo_calib.misregistration.combine.combine_pairs`) fits them jointly, and its
χ² over ``dof`` tells whether they agree. Pair covariances are the propagated noise
plus a **systematic floor** (:func:`floored`): ``pair_floor_pitch`` of DM displacement
per parameter — shifts ``f·pitch`` [m], rotation, magnification and anamorphoses
``f·pitch / r_max`` (``r_max`` the radius of the outermost actuator inside the
meta-pupil) — since the runner's own sampling leaves ~1e-3 pitch, 0.02° between pairs
that the noise alone would call inconsistent.

When the combination is inconsistent (χ²/dof beyond :func:`~morfeo_calib.
misregistration.verdict.chi2_limit`), :func:`check` names the cause:

* a **WFS label**: the WFS whose pairs, left out, leave the others consistent (e.g. the
  matrix of one WFS filed under another's name: its footprints sit at the wrong
  off-axis positions, a shift ``Δθ·h`` growing with each DM's altitude);
* otherwise the **DMs** whose own pairs disagree (per-DM χ² with the WFS pupils held),
  and for each the signature of a wrong **zenith angle (elevation) label**: the cone
  ``k = 1 − h/H(z)`` scales every footprint about its centre ``θ_w h``, which SPRINT
  sees as a magnification about the DM axis plus a shift ``−μ θ_w h`` that follows the
  footprint centres; its scale ``μ`` is fitted to the pairs' shift residuals and named
  when significant (beyond ``max_chi2_sigma`` standard deviations).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from morfeo_calib.config import derived
from morfeo_calib.config.models import SystemConfig
from morfeo_calib.misregistration.combine import (
    CombinationError,
    CombinedEstimate,
    combine_pairs,
)
from morfeo_calib.misregistration.metric import dm_frame
from morfeo_calib.misregistration.parameters import PairEstimate
from morfeo_calib.misregistration.verdict import chi2_limit


def floor_std(cfg: SystemConfig, dm: str, names: Sequence[str], floor_pitch: float) -> np.ndarray:
    """Per-parameter systematic standard deviation (SI) of ``floor_pitch`` of displacement."""
    return dm_frame(cfg, dm).pitch_std(names, floor_pitch)


def floored(cfg: SystemConfig, pairs: Sequence[PairEstimate], floor_pitch: float):
    """The pairs with the systematic floor added to their covariances (module docstring)."""
    out = []
    for p in pairs:
        if not p.valid or floor_pitch <= 0:
            out.append(p)
            continue
        f = floor_std(cfg, p.dm, p.parameters, floor_pitch)
        out.append(replace(p, covariance=np.asarray(p.covariance, float) + np.diag(f**2)))
    return out


def _pair_chi2(pairs: Sequence[PairEstimate], comb: CombinedEstimate) -> dict:
    by = {(p.wfs, p.dm): p for p in pairs}
    out = {}
    for key, r in comb.residuals.items():
        c = np.asarray(by[key].covariance, float)
        out[key] = float(r @ np.linalg.solve(c, r))
    return out


def _fits(comb: CombinedEstimate, k: float) -> bool:
    return comb.dof <= 0 or comb.chi2_per_dof <= chi2_limit(comb.dof, k)


def check(
    cfg: SystemConfig,
    pairs: Sequence[PairEstimate],
    comb: CombinedEstimate,
    zenith_angle_deg: float,
    *,
    k_sigma: float,
    estimate_wfs: bool,
) -> list[str]:
    """Reasons why the pairs do not agree (empty when they do); ``pairs`` floored."""
    if _fits(comb, k_sigma):
        return []
    head = (
        f"pair estimates inconsistent: χ²/dof {comb.chi2_per_dof:.4g} > "
        f"{chi2_limit(comb.dof, k_sigma):.4g} over {comb.dof} dof"
    )
    used = [p for p in pairs if (p.wfs, p.dm) in set(comb.used)]
    wfs_names = sorted({p.wfs for p in used})
    best = None
    if len(wfs_names) >= 3:
        for w in wfs_names:
            rest = [p for p in used if p.wfs != w]
            try:
                c = combine_pairs(cfg, rest, zenith_angle_deg, estimate_wfs=estimate_wfs)
            except CombinationError:  # nothing left to combine: not this WFS
                continue
            if _fits(c, k_sigma) and (best is None or c.chi2_per_dof < best[1]):
                best = (w, c.chi2_per_dof)
    if best is not None:
        return [
            f"{head}; WFS {best[0]} does not fit the others (without it χ²/dof "
            f"{best[1]:.3g}): a wrong WFS label?"
        ]
    chi = _pair_chi2(used, comb)
    reasons = []
    for d in sorted({p.dm for p in used}):
        own = [p for p in used if p.dm == d]
        n_obs = sum(len(p.parameters) for p in own)
        dof = n_obs - len(comb.dm_parameters.get(d, ()))
        c2 = sum(chi[(p.wfs, d)] for p in own)
        if dof <= 0 or c2 / dof <= chi2_limit(dof, k_sigma):
            continue
        msg = f"the pairs of {d} disagree (χ²/dof {c2 / dof:.3g} over {dof} dof)"
        mu = _cone_scale(cfg, own, comb, zenith_angle_deg)
        if mu is not None and abs(mu[0]) > k_sigma * mu[1]:
            msg += (
                f": their shifts follow the footprint centres θ·h with a scale of "
                f"{100 * mu[0]:.3g} ± {100 * mu[1]:.2g} % — the measurement's zenith angle "
                f"differs from its label ({zenith_angle_deg:g}°): a wrong elevation label?"
            )
        reasons.append(msg)
    return [head + ("; " + "; ".join(reasons) if reasons else "")]


def _cone_scale(cfg, own: Sequence[PairEstimate], comb: CombinedEstimate, zenith: float):
    """``(μ, σ_μ)`` of the shift residuals ``≈ −μ θ_w h`` of one DM's pairs, or None."""
    wfs_cfg = {w.name: w for w in cfg.wfs}
    h = next(d.conjugation_m for d in cfg.dms if d.name == own[0].dm)
    num = den = 0.0
    for p in own:
        if "shift_x" not in p.parameters or "shift_y" not in p.parameters:
            return None
        ix, iy = p.parameters.index("shift_x"), p.parameters.index("shift_y")
        r = comb.residuals[(p.wfs, p.dm)]
        c = np.asarray(p.covariance, float)
        src = derived.wfs_source(cfg, wfs_cfg[p.wfs], zenith)
        pattern = -h * np.array([src.theta_x, src.theta_y])
        var = np.array([c[ix, ix], c[iy, iy]])
        res = np.array([r[ix], r[iy]])
        num += float(np.sum(res * pattern / var))
        den += float(np.sum(pattern**2 / var))
    if den <= 0:
        return None
    return num / den, den**-0.5
