"""The ``pupil_registration`` product: per-WFS pupil-image registrations fitted from flux.

:func:`estimate_all` fits every flux map (:func:`~morfeo_calib.pupil.fit.fit_pupil`) with
the configuration's ``pupil`` settings and gives each WFS a verdict (converged, χ²/dof
within ``max_chi2_sigma`` standard deviations of 1, 1σ edge displacement at most
``max_std_subap``). :func:`to_product` stores, per WFS:

* ``wfs/<wfs>/registration`` — the five :class:`~morfeo_calib.sensors.lenslets.PupilImage`
  fields in order (shift_x, shift_y [subaperture], magnification, anamorphosis_0,
  anamorphosis_45 [1]; the ones not fitted are zero);
* ``wfs/<wfs>/covariance`` — over the fitted parameters then the flux scale;
* ``wfs/<wfs>/flux`` and ``…/flux_std`` — the measured map the fit used, and
  ``…/residual`` — the normalised residual ``(F − M)/σ`` per lenslet.

Metadata: per WFS the values, 1σ, χ²/dof and its limit, the 1σ edge displacement, valid
and the reason, and ``unverified`` — why a valid estimate cannot be told from another
reading of the map (:func:`ambiguity`: a 180°-rotated map, another WFS's lenslets), not
applied by ``build`` unless accepted; the *geometry fingerprint* (telescope and WFS
fields without their pupil registrations) that :mod:`~morfeo_calib.pupil.apply`
matches, and the flux maps' fingerprint. No conditions: per WFS, the newest product
holding its map decides (:mod:`~morfeo_calib.pupil.apply`).

**Edge displacement** (:func:`edge_displacement_subap`): the largest distance, in
subapertures, between where two registrations image the pupil's outer edge (sampled
every 0.5°); a shift ``δ`` gives ``|δ|``, a magnification ``m`` gives ``|m|·R/d``.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

from morfeo_calib.config import derived
from morfeo_calib.config.loader import config_sha256
from morfeo_calib.config.models import SystemConfig
from morfeo_calib.errors import MorfeoError
from morfeo_calib.products.canonical import canonical_json
from morfeo_calib.products.product import Dataset, Product
from morfeo_calib.pupil.fit import PARAMETERS, FluxMap, PupilFit, fit_pupil
from morfeo_calib.sensors.lenslets import PupilImage

PRODUCT = "pupil_registration"
VERSION = 1

_ANGLES = np.deg2rad(np.arange(0.0, 360.0, 0.5))


def geometry_sha256(cfg: SystemConfig) -> str:
    """Fingerprint of the geometry a pupil estimate is valid for: the telescope and the
    WFS fields, without the WFSs' pupil registrations."""
    dump = cfg.model_dump(mode="json")
    wfs = [{k: v for k, v in w.items() if k != "pupil_registration"} for w in dump["wfs"]]
    doc = {"telescope": dump["telescope"], "wfs": wfs}
    return hashlib.sha256(canonical_json(doc).encode()).hexdigest()


def _edge_jacobian(radius_subap: float) -> np.ndarray:
    """(n_angles, 2, 5): edge-image displacement [subap] per unit of each PupilImage field."""
    c, s = np.cos(_ANGLES), np.sin(_ANGLES)
    r = radius_subap
    j = np.zeros((len(_ANGLES), 2, 5))
    j[:, 0, 0] = 1.0
    j[:, 1, 1] = 1.0
    j[:, 0, 2], j[:, 1, 2] = r * c, r * s  # magnification: S = (1+m)·I
    j[:, 0, 3], j[:, 1, 3] = r * c, -r * s  # anamorphosis_0: diag(+a0, −a0)
    j[:, 0, 4], j[:, 1, 4] = r * s, r * c  # anamorphosis_45: offdiag a45
    return j


def edge_displacement_subap(a: PupilImage, b: PupilImage, radius_subap: float) -> float:
    """Largest displacement [subap] of the pupil's outer-edge image between ``a`` and ``b``
    (exact: the map is linear in the fields); ``radius_subap`` = R/d."""
    d = _edge_jacobian(radius_subap) @ (a.values() - b.values())
    return float(np.max(np.hypot(d[:, 0], d[:, 1])))


def edge_std_subap(fit: PupilFit, radius_subap: float) -> float:
    """1σ of the edge displacement [subap]: the largest, over the edge and over
    directions, of the propagated covariance of the fitted fields."""
    idx = [PARAMETERS.index(p) for p in fit.parameters]
    cov = np.zeros((5, 5))
    n = len(idx)
    cov[np.ix_(idx, idx)] = fit.covariance[:n, :n]
    j = _edge_jacobian(radius_subap)
    c = j @ cov @ j.transpose(0, 2, 1)
    if not np.all(np.isfinite(c)):
        return math.inf
    return float(np.sqrt(np.max(np.linalg.eigvalsh(c))))


@dataclass(frozen=True, eq=False)
class WFSVerdict:
    """One WFS's fit and its verdict; ``unverified``: why the map cannot tell its estimate
    from another reading of it (:func:`ambiguity`), ``None`` when it can."""

    fit: PupilFit
    chi2_limit: float
    edge_std_subap: float
    valid: bool
    reason: str | None
    unverified: str | None = None


def verdict(cfg: SystemConfig, fit: PupilFit) -> WFSVerdict:
    """Valid when converged, χ²/dof within the limit and the 1σ edge displacement small."""
    st = cfg.pupil
    w = next(x for x in cfg.wfs if x.name == fit.wfs)
    limit = 1.0 + st.max_chi2_sigma * math.sqrt(2.0 / fit.dof)
    std = edge_std_subap(fit, 0.5 * w.n_subap)
    reason = None
    if not fit.converged:
        reason = f"the fit did not converge in {fit.iterations} iterations"
    elif not fit.chi2_per_dof <= limit:
        reason = (
            f"χ²/dof {fit.chi2_per_dof:.3g} > {limit:.3g}: the flux map does not fit the "
            "pupil model at the stated noise"
        )
    elif not std <= st.max_std_subap:
        reason = f"1σ edge displacement {std:.3g} subaperture > max_std_subap {st.max_std_subap:g}"
    return WFSVerdict(fit, limit, std, reason is None, reason)


def _same_lenslets(a, b) -> bool:
    return a.n_subap == b.n_subap and math.isclose(
        a.lenslet_rotation_deg, b.lenslet_rotation_deg, abs_tol=1e-9
    )


def ambiguity(cfg: SystemConfig, flux: FluxMap, fit: PupilFit) -> str | None:
    """Why the map cannot tell its estimate ``fit`` from another reading of it, or None.

    A map is read under the WFS's lenslet geometry, in the orientation of the file. Two
    errors of that reading leave no trace in the fit when the pupil is symmetric under
    them: the map **rotated by 180°** (a file written upside down: the annulus and six
    vanes are symmetric, a shift ``δ`` reads as ``−δ``) — flagged when the rotated map
    fits within the χ² limit with an edge displacement from ``fit`` above
    ``pupil.update_threshold_subap``; and **another WFS's map** filed under this name —
    flagged when another WFS has the same lenslets (number and rotation: the same map
    fits both exactly as well) or the map fits the other WFS's lenslet geometry within
    the χ² limit."""
    st = cfg.pupil
    sensors = {w.name: w for w in cfg.wfs}
    w = sensors[flux.wfs]
    pupil = derived.pupil(cfg)
    limit = 1.0 + st.max_chi2_sigma * math.sqrt(2.0 / fit.dof)
    why = []
    turned = FluxMap(flux.wfs, np.rot90(flux.flux, 2), np.rot90(flux.std, 2), flux.source)
    alt = fit_pupil(turned, derived.lenslet_grid(cfg, w), pupil, st.parameters)
    moved = edge_displacement_subap(alt.image, fit.image, 0.5 * w.n_subap)
    if alt.chi2_per_dof <= limit and moved > st.update_threshold_subap:
        why.append(
            f"the map rotated by 180° fits as well (χ²/dof {alt.chi2_per_dof:.3g}) with the "
            f"pupil edge {moved:.3g} subaperture elsewhere: the map's orientation cannot be "
            "checked from the map"
        )
    twins = []
    for o in cfg.wfs:
        if o.name == w.name or o.n_subap != w.n_subap:
            continue
        if _same_lenslets(o, w):
            twins.append(f"{o.name} (same lenslets)")
            continue
        other = fit_pupil(flux, derived.lenslet_grid(cfg, o), pupil, st.parameters)
        if other.converged and other.chi2_per_dof <= limit:
            twins.append(f"{o.name} (χ²/dof {other.chi2_per_dof:.3g})")
    if twins:
        why.append(
            f"the map fits the lenslets of {', '.join(twins)} as well: a map filed under "
            "the wrong WFS name would not be noticed"
        )
    return "; ".join(why) or None


def estimate_all(cfg: SystemConfig, maps: Sequence[FluxMap]) -> list[WFSVerdict]:
    """Fit every flux map (one per WFS of the configuration), judge it and, when valid,
    say whether it is verified (:func:`ambiguity`)."""
    sensors = {w.name: w for w in cfg.wfs}
    seen = set()
    out = []
    for m in maps:
        if m.wfs not in sensors:
            raise MorfeoError(f"flux map for {m.wfs!r}: no such WFS; WFSs: {sorted(sensors)}")
        if m.wfs in seen:
            raise MorfeoError(f"flux map for {m.wfs!r} given twice")
        seen.add(m.wfs)
        w = sensors[m.wfs]
        if w.n_subap < 2:
            raise MorfeoError(f"{m.wfs}: a single-lenslet sensor has no pupil image to register")
        grid = derived.lenslet_grid(cfg, w)
        fit = fit_pupil(m, grid, derived.pupil(cfg), cfg.pupil.parameters)
        v = verdict(cfg, fit)
        if v.valid:
            v = replace(v, unverified=ambiguity(cfg, m, fit))
        out.append(v)
    return out


def flux_sha256(maps: Sequence[FluxMap]) -> str:
    h = hashlib.sha256()
    for m in sorted(maps, key=lambda m: m.wfs):
        h.update(m.wfs.encode())
        h.update(np.ascontiguousarray(m.flux, dtype="<f8").tobytes())
        h.update(np.ascontiguousarray(m.std, dtype="<f8").tobytes())
    return h.hexdigest()


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def to_product(
    cfg: SystemConfig, verdicts: Sequence[WFSVerdict], maps: Sequence[FluxMap], *, source: str
) -> Product:
    """The ``pupil_registration`` product (module docstring)."""
    data: dict[str, Dataset] = {}
    meta_wfs: dict[str, Mapping] = {}
    by_name = {m.wfs: m for m in maps}
    for v in verdicts:
        f = v.fit
        pre = f"wfs/{f.wfs}"
        data[f"{pre}/registration"] = Dataset(f.image.values(), "1", ("field",))
        data[f"{pre}/covariance"] = Dataset(np.asarray(f.covariance), "1", ("param", "param"))
        data[f"{pre}/flux"] = Dataset(np.asarray(by_name[f.wfs].flux, float), "1", ("v", "u"))
        data[f"{pre}/flux_std"] = Dataset(np.asarray(by_name[f.wfs].std, float), "1", ("v", "u"))
        data[f"{pre}/residual"] = Dataset(np.asarray(f.residual, float), "1", ("v", "u"))
        meta_wfs[f.wfs] = {
            "values": {n: float(getattr(f.image, n)) for n in PARAMETERS},
            "std": {n: _finite(f.std_of(n)) for n in f.parameters},
            "parameters": list(f.parameters),
            "scale": f.scale,
            "chi2_per_dof": _finite(f.chi2_per_dof),
            "chi2_limit": v.chi2_limit,
            "dof": f.dof,
            "iterations": f.iterations,
            "converged": f.converged,
            "edge_std_subap": _finite(v.edge_std_subap),
            "valid": v.valid,
            "reason": v.reason,
            "unverified": v.unverified,
        }
    geo = geometry_sha256(cfg)
    fsha = flux_sha256(maps)
    slice_ = {"geometry_sha256": geo, "pupil": cfg.pupil.model_dump(mode="json")}
    key_doc = {"stage": PRODUCT, "version": VERSION, "slice": slice_, "flux": fsha}
    key = PRODUCT + "-" + hashlib.sha256(canonical_json(key_doc).encode()).hexdigest()[:32]
    metadata = {
        "stage": PRODUCT,
        "stage_version": VERSION,
        "valid": all(v.valid for v in verdicts),
        "unverified": [f"{v.fit.wfs}: {v.unverified}" for v in verdicts if v.unverified],
        "config_name": cfg.name,
        "geometry_sha256": geo,
        "flux_sha256": fsha,
        "source": source,
        "wfs": meta_wfs,
        "field_order": list(PARAMETERS),
        "units": "shift_x, shift_y: subaperture (lenslet axes); the others: 1",
    }
    return Product(
        product=PRODUCT,
        key=key,
        datasets=data,
        config_sha256=config_sha256(cfg),
        config_slice=slice_,
        inputs={},
        conditions={},
        metadata=metadata,
    )
