"""The ``misregistration`` product: SPRINT estimates, their uncertainties and history.

:func:`estimate_all` runs the per-pair estimator
(:func:`~morfeo_calib.misregistration.estimator.estimate_pair`) on every measured (WFS,
DM) matrix, starting from the geometry the configuration assumes
(``dms[i].misregistration``), then combines the pairs into per-DM (and per-WFS pupil)
parameters (:func:`~morfeo_calib.misregistration.combine.combine_pairs`).
:func:`to_product` stores the outcome:

* ``pairs/<wfs>/<dm>/values`` — the estimated parameters (``parameters`` attribute order,
  SI: m, rad, 1), ``…/std`` and ``…/covariance`` (propagated measurement noise),
  ``…/history`` (iteration × parameter), ``…/optical_gains`` (per probe mode);
* ``dms/<dm>/misregistration`` — the combined DM placement, all six
  :class:`~morfeo_calib.optics.misregistration.Misregistration` fields in order
  (shift_x_m, shift_y_m, rotation_rad, magnification, anamorphosis_0, anamorphosis_45),
  and ``dms/<dm>/covariance`` over the estimated parameters;
* ``wfs/<wfs>/pupil`` and ``…/covariance`` — per-WFS pupil parameters where estimated.

The metadata say whether the estimate is valid (every pair converged inside the capture
range, the combination consistent), list invalid pairs with the reason, which DMs'
estimates are **unverified** (``unverified``, and ``dms.<dm>.unverified``: seen by a
single measurement pair, or measured without a noise statement —
:func:`unverified_dms`; not applied by ``build`` unless accepted), the degeneracies
of the combination, the measurement's fingerprint and the *geometry fingerprint* of the
configuration (everything but the DM mis-registrations) that
:mod:`~morfeo_calib.misregistration.apply` matches before using the estimate. Products
have no conditions: per DM, the newest one that estimated it decides
(:mod:`~morfeo_calib.misregistration.apply`).
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from morfeo_calib.config.loader import config_sha256
from morfeo_calib.config.models import SystemConfig
from morfeo_calib.misregistration.combine import WFS_PARAMETERS, CombinedEstimate
from morfeo_calib.misregistration.measurement import MeasuredInteraction
from morfeo_calib.misregistration.parameters import PairEstimate
from morfeo_calib.modes.planes import ModalBasis
from morfeo_calib.optics.misregistration import Misregistration
from morfeo_calib.products.canonical import canonical_json
from morfeo_calib.products.product import Dataset, Product
from morfeo_calib.schedule.conditions import dm_misregistration

PRODUCT = "misregistration"
VERSION = 1

#: Configuration fields the estimate depends on (besides the DM mis-registrations).
GEOMETRY_READS = ("telescope", "lgs", "wfs", "dms", "misregistration")


def geometry_sha256(cfg: SystemConfig) -> str:
    """Fingerprint of the geometry an estimate is valid for: the configuration's
    telescope, LGS, WFS and DM fields, *without* the DMs' mis-registrations."""
    dump = cfg.model_dump(mode="json")
    dms = [{k: v for k, v in d.items() if k != "misregistration"} for d in dump["dms"]]
    doc = {"telescope": dump["telescope"], "lgs": dump["lgs"], "wfs": dump["wfs"], "dms": dms}
    return hashlib.sha256(canonical_json(doc).encode()).hexdigest()


def measurement_sha256(measurements: Sequence[MeasuredInteraction]) -> str:
    h = hashlib.sha256()
    for m in sorted(measurements, key=lambda m: m.pair):
        h.update(canonical_json([m.wfs, m.dm, list(m.probe_modes), m.zenith_angle_deg]).encode())
        h.update(np.ascontiguousarray(m.matrix, dtype="<f8").tobytes())
    return h.hexdigest()


@dataclass(frozen=True, eq=False)
class EstimationOutcome:
    """Pair estimates, their combination and the overall verdict."""

    pairs: tuple[PairEstimate, ...]
    combined: CombinedEstimate | None  # None when a pair failed (nothing combined)
    dm_estimates: dict[str, Misregistration]
    valid: bool
    reasons: tuple[str, ...]
    zenith_angle_deg: float
    initial: dict[str, Misregistration] = field(default_factory=dict)
    dm_std_pitch: dict[str, float] = field(default_factory=dict)
    unverified: dict[str, str] = field(default_factory=dict)  # DM → why it is unchecked


def estimate_all(
    cfg: SystemConfig,
    measurements: Sequence[MeasuredInteraction],
    *,
    bases: Mapping[str, ModalBasis] | None = None,
    initial: Mapping[str, Misregistration] | None = None,
) -> EstimationOutcome:
    """SPRINT on every measured pair, then the MCAO combination (module docstring).

    ``initial`` (per DM) defaults to the configured ``dms[i].misregistration``;
    ``bases`` to the DMs' modal bases computed from the configuration. Raises
    :class:`~morfeo_calib.misregistration.measurement.BadMeasurement` for a measurement
    that cannot be used (the estimate is refused, not returned).
    """
    from morfeo_calib.misregistration.combine import combine_pairs
    from morfeo_calib.misregistration.estimator import estimate_pair
    from morfeo_calib.modes.planes import modal_basis, plane_models

    if not measurements:
        from morfeo_calib.misregistration.measurement import BadMeasurement

        raise BadMeasurement("no measured interaction matrix given")
    dms = {d.name: d for d in cfg.dms}
    start = {d.name: dm_misregistration(d) for d in cfg.dms}
    start.update(initial or {})
    zeniths = {round(m.zenith_angle_deg, 6) for m in measurements}
    if len(zeniths) != 1:
        from morfeo_calib.misregistration.measurement import BadMeasurement

        raise BadMeasurement(f"measurements at several zenith angles {sorted(zeniths)}")
    planes = plane_models(cfg)
    bases = dict(bases or {})
    pairs = []
    for m in measurements:
        if m.dm not in dms:
            from morfeo_calib.misregistration.measurement import BadMeasurement

            raise BadMeasurement(f"measured interaction names unknown DM {m.dm!r}")
        if m.dm not in bases:
            bases[m.dm] = modal_basis(cfg, planes[m.dm])
        pairs.append(estimate_pair(cfg, m, basis=bases[m.dm], initial=start[m.dm]))
    z = float(measurements[0].zenith_angle_deg)
    st = cfg.misregistration
    reasons = [f"{p.wfs}/{p.dm}: {p.reason}" for p in pairs if not p.valid]
    combined = None
    dm_est: dict[str, Misregistration] = {}
    std_pitch: dict[str, float] = {}
    if not reasons:
        from morfeo_calib.misregistration import consistency

        used = consistency.floored(cfg, pairs, st.pair_floor_pitch)
        combined = combine_pairs(cfg, used, z, estimate_wfs=st.estimate_wfs_pupils)
        dm_est = dict(combined.dms)
        std_pitch = {
            d: dm_std_pitch(cfg, d, dm_est[d], combined.dm_parameters[d], combined.dm_covariance[d])
            for d in dm_est
        }
        reasons += consistency.check(
            cfg,
            used,
            combined,
            z,
            k_sigma=st.max_chi2_sigma,
            estimate_wfs=st.estimate_wfs_pupils,
        )
    return EstimationOutcome(
        tuple(pairs),
        combined,
        dm_est,
        not reasons,
        tuple(reasons),
        z,
        dict(start),
        std_pitch,
        unverified_dms(pairs, list(dm_est)),
    )


def unverified_dms(pairs: Sequence[PairEstimate], dms: Sequence[str]) -> dict[str, str]:
    """Why each DM's estimate cannot be checked (DM → reason; a verified DM is absent):
    fewer than two valid measurement pairs see it (no cross-pair consistency), or a
    pair's own verdict could not be tested (:attr:`PairEstimate.unverified`)."""
    out = {}
    for d in dms:
        own = [p for p in pairs if p.dm == d and p.valid]
        why = [f"{p.wfs}/{p.dm}: {p.unverified}" for p in own if p.unverified]
        if len(own) < 2:
            seen = ", ".join(f"{p.wfs}/{p.dm}" for p in own) or "none"
            why.insert(
                0,
                f"{d} is seen by {len(own)} measurement pair ({seen}): no second pair to "
                "cross-check it",
            )
        if why:
            out[d] = "; ".join(why)
    return out


def dm_std_pitch(
    cfg: SystemConfig,
    dm: str,
    estimate: Misregistration,
    names: Sequence[str],
    covariance: np.ndarray,
) -> float:
    """1σ of a DM placement as a displacement [pitch]: the largest, over the actuators
    inside the meta-pupil, of the standard deviation of the actuator's position along its
    worst direction, ``max_a √λ_max(J_a C J_aᵀ)`` (``J_a``: the actuator's beam-frame
    position per SI unit of each parameter, by central differences)."""
    from morfeo_calib.misregistration.metric import dm_frame
    from morfeo_calib.misregistration.parameters import vector, with_vector

    frame = dm_frame(cfg, dm)
    c = np.asarray(covariance, dtype=float)
    if not np.all(np.isfinite(c)):
        return float("inf")
    v0 = vector(estimate, names)
    jac = []
    for i, n in enumerate(names):
        h = 1e-6 if n.startswith("shift") else 1e-8
        e = np.zeros(len(names))
        e[i] = h
        plus = with_vector(estimate, names, v0 + e).dm_to_beam()(frame.actuators)
        minus = with_vector(estimate, names, v0 - e).dm_to_beam()(frame.actuators)
        jac.append((plus - minus) / (2 * h))
    j = np.stack(jac, axis=-1)  # (n_act, 2, n_par)
    m = np.einsum("aik,kl,ajl->aij", j, c, j)
    lam = np.linalg.eigvalsh(m)[:, -1]
    return float(np.sqrt(max(float(lam.max()), 0.0))) / frame.pitch_m


def _finite_or_none(x: float | None) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)


def _vec(m: Misregistration) -> np.ndarray:
    return np.array([getattr(m, n) for n in Misregistration.parameter_names()], dtype=float)


def to_product(
    cfg: SystemConfig,
    outcome: EstimationOutcome,
    measurements: Sequence[MeasuredInteraction],
    *,
    source: str,
    bases_key: str | None = None,
) -> Product:
    """The ``misregistration`` product of an estimation (module docstring); ``bases_key``:
    the ``modal_bases`` product the probe modes came from (listed as an input)."""
    out: dict[str, Dataset] = {}
    pair_meta = {}
    for p in outcome.pairs:
        pre = f"pairs/{p.wfs}/{p.dm}"
        out[f"{pre}/values"] = Dataset(p.values, "SI", ("parameter",))
        out[f"{pre}/std"] = Dataset(p.std, "SI", ("parameter",))
        out[f"{pre}/covariance"] = Dataset(
            np.asarray(p.covariance, float), "SI", ("parameter", "parameter")
        )
        hist = np.array(
            [[h["parameters"][n] for n in p.parameters] for h in p.history], dtype=float
        ).reshape(-1, len(p.parameters))
        out[f"{pre}/history"] = Dataset(hist, "SI", ("iteration", "parameter"))
        out[f"{pre}/optical_gains"] = Dataset(np.asarray(p.optical_gains, float), "1", ("probe",))
        pair_meta[f"{p.wfs}/{p.dm}"] = {
            "valid": p.valid,
            "reason": p.reason,
            "converged": p.converged,
            "iterations": p.iterations,
            "recentrings": p.recentrings,
            "signal_correlation": p.signal_correlation,
            "residual_rms": p.residual_rms,
            "chi2_per_dof": _finite_or_none(p.chi2_per_dof),
            "chi2_limit": _finite_or_none(p.chi2_limit),
            "min_probe_snr": (
                None if p.probe_snr is None else _finite_or_none(float(np.min(p.probe_snr)))
            ),
            "outliers": int(p.outliers),
            "parameters": list(p.parameters),
            "chi2_noise_per_dof": _finite_or_none(p.chi2_noise_per_dof),
            "chi2_lower": _finite_or_none(p.chi2_lower),
            "unverified": p.unverified,
        }
    comb = outcome.combined
    dm_meta = {}
    for name, m in outcome.dm_estimates.items():
        out[f"dms/{name}/misregistration"] = Dataset(_vec(m), "SI", ("field",))
        cov = getattr(comb, "dm_covariance", {}).get(name)
        if cov is not None:
            out[f"dms/{name}/covariance"] = Dataset(
                np.asarray(cov, float), "SI", ("parameter", "parameter")
            )
        dm_meta[name] = {k: getattr(m, k) for k in Misregistration.parameter_names()}
        if name in outcome.dm_std_pitch:
            dm_meta[name]["std_pitch"] = _finite_or_none(outcome.dm_std_pitch[name])
        dm_meta[name]["unverified"] = outcome.unverified.get(name)
    wfs_meta = {}
    if comb is not None:
        for name in comb.wfs_estimated:
            vals = comb.wfs[name].values()
            out[f"wfs/{name}/pupil"] = Dataset(vals, "SI", ("parameter",))
            out[f"wfs/{name}/covariance"] = Dataset(
                np.asarray(comb.wfs_covariance[name], float), "SI", ("parameter", "parameter")
            )
            wfs_meta[name] = dict(zip(WFS_PARAMETERS, (float(v) for v in vals), strict=True))
    degeneracies = [
        {"description": str(d.description), "singular_value": float(d.singular_value)}
        for d in (getattr(comb, "degeneracies", None) or ())
    ]
    meas_sha = measurement_sha256(measurements)
    slice_ = {
        "geometry_sha256": geometry_sha256(cfg),
        "misregistration": cfg.misregistration.model_dump(mode="json"),
        "initial": {k: _vec(v).tolist() for k, v in outcome.initial.items()},
    }
    key_doc = {"stage": PRODUCT, "version": VERSION, "slice": slice_, "measurement": meas_sha}
    key = "misregistration-" + hashlib.sha256(canonical_json(key_doc).encode()).hexdigest()[:32]
    metadata = {
        "stage": PRODUCT,
        "stage_version": VERSION,
        "valid": outcome.valid,
        "reasons": list(outcome.reasons),
        "unverified": [f"{d}: {r}" for d, r in sorted(outcome.unverified.items())],
        "zenith_angle_deg": outcome.zenith_angle_deg,
        "config_name": cfg.name,
        "geometry_sha256": slice_["geometry_sha256"],
        "measurement_sha256": meas_sha,
        "source": source,
        "pairs": pair_meta,
        "dms": dm_meta,
        "wfs_pupils": wfs_meta,
        "degeneracies": degeneracies,
        "chi2_per_dof": _finite_or_none(None if comb is None else comb.chi2_per_dof),
        "dof": None if comb is None else int(comb.dof),
        "gauge": None if comb is None else comb.gauge,
        "skipped_pairs": [] if comb is None else [list(x) for x in comb.skipped],
        "field_order": list(Misregistration.parameter_names()),
    }
    return Product(
        product=PRODUCT,
        key=key,
        datasets=out,
        config_sha256=config_sha256(cfg),
        config_slice=slice_,
        inputs={} if bases_key is None else {"modal_bases": bases_key},
        conditions={},
        metadata=metadata,
    )
