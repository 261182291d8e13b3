"""New LUT entries from the Ref loop's converged modal offsets over many observations
(seed Sec. "Truth Sensing": "long-term statistical averaging over multiple observations …
filters out zero-mean transient sodium fluctuations, isolating the deterministic optical
flexures"; a persistent sodium bias is kept, "beneficially captured by the LUT").

Per observation (:class:`~morfeo_calib.ncpa.telemetry.Observation`):

1. samples count once ``converged_after_s`` have passed since its first sample and where
   flagged converged; samples outside the table plus its margins are dropped;
2. each modal offset ``r`` [m, HO modes] is expressed on the LUT basis by least squares on
   the observation's modal images ``M_o`` — the preset's ``Mc·G`` (the HO loop's modal
   deformation of a unit Zernike, with the command matrix of the observation's elevation)
   when given, else the LUT's pupil-DM fit ``M`` — ``c = M_o⁺ r`` (the part of ``r``
   outside their span is reported);
3. each sample goes to the cell of its nearest node and is carried to that node with
   the parent LUT's shape, ``c_node = c − L(condition) + L(node)`` (exact when the parent's
   variation inside the cell is right; no bias from where in the cell the samples lie);
4. the observation's value in a cell is the mean of its samples there.

Per cell, over the observations that visited it (``n_i`` samples each): the
coefficient-wise median ``m_k`` and robust standard deviation
``s_k = 1.4826·median_i |x_ik − m_k|``, floored at the same figure pooled over every
coefficient (a coefficient that hardly varies, or a handful of observations, does not
make the scale collapse; absolute floor 0.01 nm); observation ``i`` is an outlier when
``max_k |x_ik − m_k|/s_k > outlier_sigma`` (a lost loop, a bad night); with at least
``min_observations`` inliers the cell's new entry is their sample-weighted mean,
otherwise it keeps the parent's. The update is issued only when its largest change over
the cells, RMS over the basis, reaches ``min_change_nm``; it is a new LUT (version + 1,
pointing at its parent).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field, replace

import numpy as np

from morfeo_calib.ncpa.axes import interpolate
from morfeo_calib.ncpa.lut import NCPALut
from morfeo_calib.ncpa.telemetry import Observation, TelemetryError
from morfeo_calib.units import NM

#: Floor of the robust scale (identical observations).
_SCALE_FLOOR_M = 0.01 * NM


@dataclass
class UpdateOutcome:
    """What :func:`fit_update` found; ``lut`` is None when no update is issued."""

    lut: NCPALut | None
    max_change_m: float
    updated_cells: int
    counts: np.ndarray
    rejected: list[dict] = field(default_factory=list)
    out_of_span: dict[str, float] = field(default_factory=dict)  # observation -> fraction
    reason: str = ""

    @property
    def issued(self) -> bool:
        return self.lut is not None


def _cell_values(parent: NCPALut, obs: Observation, settings, images: np.ndarray):
    """{node: (mean basis coefficients, n samples)} of one observation, and the fraction
    of its modal-offset energy outside the modal images' span."""
    t = np.asarray(obs.time_s, dtype=float)
    keep = np.asarray(obs.converged, dtype=bool) & (t - t[0] >= settings.converged_after_s)
    inside = np.array(
        [
            parent.axes.inside(e, h)
            for e, h in zip(obs.elevation_deg, obs.sodium_altitude_m, strict=True)
        ]
    )
    keep &= inside
    r = np.asarray(obs.modal_offsets, dtype=float)[keep]
    if r.shape[0] == 0:
        return {}, 0.0
    c = r @ np.linalg.pinv(images).T
    resid = r - c @ images.T
    total = float(np.sum(r**2))
    frac = float(np.sum(resid**2) / total) if total > 0 else 0.0
    acc: dict[tuple[int, int, int], list[np.ndarray]] = {}
    conds = np.column_stack([obs.elevation_deg, obs.derotation_deg, obs.sodium_altitude_m])[keep]
    for ci, (e, rot, h) in zip(c, conds, strict=True):
        node = parent.axes.nearest(e, rot, h)
        here = interpolate(parent.coefficients, parent.weights(e, rot, h))
        acc.setdefault(node, []).append(ci - here + parent.coefficients[node])
    return {n: (np.mean(v, axis=0), len(v)) for n, v in acc.items()}, frac


def robust_mean(
    values: np.ndarray, outlier_sigma: float, samples: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(sample-weighted mean of the inliers, inlier mask) of ``values`` (n_obs, k) with
    ``samples`` per observation (module docstring rule; ``None``: equal weights)."""
    x = np.asarray(values, dtype=float)
    n = np.ones(x.shape[0]) if samples is None else np.asarray(samples, dtype=float)
    med = np.median(x, axis=0)
    dev = np.abs(x - med)
    pooled = max(1.4826 * float(np.median(dev)), _SCALE_FLOOR_M)
    s = np.maximum(1.4826 * np.median(dev, axis=0), pooled)
    ok = np.max(dev / s, axis=1) <= outlier_sigma
    return np.average(x[ok], axis=0, weights=n[ok]), ok


def fit_update(
    parent: NCPALut, observations: list[Observation], settings, images=None
) -> UpdateOutcome:
    """Fit new LUT entries (module docstring); ``settings`` is ``cfg.ncpa.update``;
    ``images`` one (n_dm_modes, n_basis) matrix (or None) per observation."""
    n_modes = parent.modal_images.shape[0]
    for o in observations:
        if o.modal_offsets.shape[1] != n_modes:
            raise TelemetryError(
                f"telemetry {o.name}: {o.modal_offsets.shape[1]} modal offsets per sample, "
                f"the LUT's HO basis has {n_modes}"
            )
        if o.dm_modes and parent.dm_modes and o.dm_modes != parent.dm_modes:
            raise TelemetryError(
                f"telemetry {o.name}: DM modes {o.dm_modes} differ from the LUT's {parent.dm_modes}"
            )
    images = list(images) if images is not None else [None] * len(observations)
    if len(images) != len(observations):
        raise ValueError("give one modal-image matrix (or None) per observation")
    per_cell: dict[tuple[int, int, int], list[tuple[str, np.ndarray, int]]] = {}
    span = {}
    for o, m in zip(observations, images, strict=True):
        m = parent.modal_images if m is None else np.asarray(m, dtype=float)
        if m.shape != parent.modal_images.shape:
            raise ValueError(
                f"modal images of shape {m.shape}, the LUT's {parent.modal_images.shape}"
            )
        vals, frac = _cell_values(parent, o, settings, m)
        span[o.name] = frac
        for node, (v, n) in vals.items():
            per_cell.setdefault(node, []).append((o.name, v, n))
    new = parent.coefficients.copy()
    counts = np.zeros(parent.axes.shape, dtype=np.int64)
    rejected = []
    changes = []
    for node, items in sorted(per_cell.items()):
        if len(items) < settings.min_observations:
            continue
        x = np.array([v for _, v, _ in items])
        mean, ok = robust_mean(x, settings.outlier_sigma, np.array([n for _, _, n in items]))
        rejected += [
            {"observation": name, "cell": [int(i) for i in node]}
            for (name, _, _), k in zip(items, ok, strict=True)
            if not k
        ]
        if int(ok.sum()) < settings.min_observations:
            continue
        new[node] = mean
        counts[node] = int(ok.sum())
        changes.append(float(np.linalg.norm(mean - parent.coefficients[node])))
    max_change = max(changes, default=0.0)
    lut = None
    if not changes:
        reason = (
            f"no cell has {settings.min_observations} converged observations "
            "(ncpa.update.min_observations)"
        )
    elif max_change < settings.min_change_nm * NM:
        reason = (
            f"largest change {max_change / NM:.3g} nm is below "
            f"ncpa.update.min_change_nm {settings.min_change_nm:g} nm"
        )
    else:
        reason = ""
        assert parent.counts is not None  # NCPALut.__post_init__ fills it
        lut = replace(
            parent,
            coefficients=new,
            counts=np.maximum(counts, parent.counts),
            version=parent.version + 1,
            key=None,
            root_key=parent.root_key or parent.key,
        )
    return UpdateOutcome(lut, max_change, len(changes), counts, rejected, span, reason)


def observations_digest(observations: list[Observation]) -> str:
    """SHA-256 over the observations' arrays (the content the update was fitted from)."""
    h = hashlib.sha256()
    for o in observations:
        for a in (
            o.time_s,
            o.modal_offsets,
            o.elevation_deg,
            o.derotation_deg,
            o.sodium_altitude_m,
            o.converged,
        ):
            arr = np.ascontiguousarray(np.asarray(a, dtype=float))
            h.update(str(arr.shape).encode())
            h.update(arr.tobytes())
    return h.hexdigest()
