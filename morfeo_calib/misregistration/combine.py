"""MCAO combination of SPRINT pair estimates into per-DM and per-WFS mis-registrations.

SPRINT estimates one (WFS ``w``, DM ``d``) pair at a time: its
:class:`~morfeo_calib.misregistration.parameters.PairEstimate` is the *effective*
mis-registration ``G_wd`` of DM ``d`` as seen by WFS ``w`` — a
:class:`~morfeo_calib.optics.misregistration.Misregistration` in the DM plane, about the
optical axis (frames and signs: :mod:`morfeo_calib.optics.misregistration`). In an MCAO
system ``G_wd`` mixes two physical causes:

* the DM's own mis-registration ``a_d`` (the parameters SPRINT estimates for that DM,
  ``F_d = R(rotation)·S·a + shift``, DM frame → beam frame);
* the WFS's pupil (lenslet-array) mis-registration ``b_w`` = ``(shift_x, shift_y
  [m, pupil plane], rotation [rad], magnification)``, relative to the telescope pupil:
  the lenslet that nominally looks at pupil point ``p`` looks at
  ``W_w(p) = (1 + magnification)·R(rotation)·p + shift``.

Forward model. The lenslet → DM map of the pair is ``F_d⁻¹ ∘ C_wd ∘ W_w ∘ R(ρ)`` with
``C_wd(p) = k p + θ_w h_d`` the cone (``k = 1 − h_d/H_w``). SPRINT fits it with
``G_wd⁻¹ ∘ C_wd ∘ R(ρ)``, hence

    ``G_wd = (C_wd ∘ W_w⁻¹ ∘ C_wd⁻¹) ∘ F_d``.

``C W⁻¹ C⁻¹`` is the WFS perturbation carried to the DM plane: its rotation and
magnification act about the footprint centre ``θ_w h_d`` (not the axis), so they also
shift the DM there, and a WFS shift ``δ`` becomes a DM-plane shift ``−k δ``. ``G_wd`` is
decomposed back into Misregistration parameters by the polar decomposition of its 2×2
part (rotation × symmetric stretch; :func:`decompose`).

Estimation. The model is linearised numerically (central differences of the affine
composition and decomposition, :func:`pair_model`) and solved by Gauss–Newton weighted
least squares over all valid pair estimates, the weights being the inverse pair
covariances. Parameters are scaled for the SVD (shifts by the pupil radius, the others
dimensionless), and the singular vectors of the whitened Jacobian with singular values
below ``rtol × largest`` are the unobservable combinations, reported as
:class:`Degeneracy` (e.g. the common shift of every WFS pupil by ``δ`` with every DM
shifted by ``k_d δ``, which no pair can see).

Gauge. The WFS pupils are held by their own pupil-image control (seed paper,
Sec. "WFS Pupil Image Control"), so degenerate combinations are attributed to the DMs:
among the least-squares solutions (solution + any null-space combination) the one with
the **minimum norm of the WFS parameters** (scaled units) is chosen; a null direction
with no WFS component (a DM combination no pair sees) is set to zero (minimum norm).
The covariances are those of the gauged solution (``P N⁺ Pᵀ``, with ``N`` the normal
matrix and ``P`` the gauge projection). WFS parameters are estimated only when
``estimate_wfs`` and the WFS sees a DM that another WFS also sees; otherwise they are
zero and each DM's parameters are the weighted combination of its pairs.

Units: SI throughout (m, rad, dimensionless), as in
:mod:`morfeo_calib.misregistration.parameters`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from morfeo_calib.config import derived
from morfeo_calib.config.models import SystemConfig
from morfeo_calib.errors import MorfeoError
from morfeo_calib.misregistration.parameters import FIELD, PairEstimate, vector, with_vector
from morfeo_calib.optics.misregistration import (
    AffineMap,
    Misregistration,
    pupil_to_plane,
    rotation_matrix,
)

#: The WFS pupil parameters (configuration-style names; SI units m, m, rad, 1).
WFS_PARAMETERS = ("shift_x", "shift_y", "rotation", "magnification")

#: Smallest residual row norm (relative to the largest) of a null-space pivot parameter.
PIVOT_RTOL = 1e-3

#: Central-difference steps of the numerical Jacobians (SI, per parameter kind).
_STEP = {"shift": 1e-5, "angle": 1e-7}


class CombinationError(MorfeoError):
    """No valid pair estimate to combine, or estimates that cannot be combined."""


@dataclass(frozen=True)
class WFSPupil:
    """A WFS lenslet array's pupil mis-registration (module docstring for the convention)."""

    shift_x_m: float = 0.0
    shift_y_m: float = 0.0
    rotation_rad: float = 0.0
    magnification: float = 0.0

    def values(self) -> np.ndarray:
        return np.array([self.shift_x_m, self.shift_y_m, self.rotation_rad, self.magnification])

    @classmethod
    def from_values(cls, v: Sequence[float] | np.ndarray) -> WFSPupil:
        return cls(*(float(x) for x in v))

    def pupil_map(self) -> AffineMap:
        """``W``: nominal pupil point → pupil point the lenslet actually sees."""
        return AffineMap.from_arrays(
            (1.0 + self.magnification) * rotation_matrix(self.rotation_rad),
            (self.shift_x_m, self.shift_y_m),
        )


@dataclass(frozen=True)
class Degeneracy:
    """An unobservable combination of parameters.

    ``vector`` maps ``"DM.param"`` / ``"WFS.param"`` to the SI component of the unit
    (scaled-units) singular vector; ``singular_value`` is that of the whitened, scaled
    Jacobian and ``relative`` its ratio to the largest.
    """

    description: str
    singular_value: float
    relative: float
    vector: dict[str, float]


@dataclass(frozen=True, eq=False)
class CombinedEstimate:
    """Per-DM and per-WFS mis-registrations from all pair estimates (module docstring).

    ``dms[d]``: the DM's Misregistration (the non-estimated fields keep the pairs' initial
    values); ``dm_covariance[d]`` over ``dm_parameters[d]`` (SI). ``wfs[w]`` and
    ``wfs_covariance[w]`` over :data:`WFS_PARAMETERS` (zero, with zero covariance, for a
    WFS not estimated). ``covariance`` is the full one over ``names`` (``"DM.param"`` then
    ``"WFS.param"``). ``chi2``/``dof``: consistency of the pairs with the model
    (``chi2_per_dof`` ≈ 1 for consistent pairs, NaN for ``dof = 0``). ``used``: the pairs
    used; ``skipped``: ``(wfs, dm, reason)`` of the invalid or unusable ones.
    """

    dms: dict[str, Misregistration]
    dm_parameters: dict[str, tuple[str, ...]]
    dm_covariance: dict[str, np.ndarray]
    wfs: dict[str, WFSPupil]
    wfs_estimated: tuple[str, ...]
    wfs_covariance: dict[str, np.ndarray]
    names: tuple[str, ...]
    covariance: np.ndarray
    degeneracies: tuple[Degeneracy, ...]
    singular_values: np.ndarray
    chi2: float
    dof: int
    used: tuple[tuple[str, str], ...]
    skipped: tuple[tuple[str, str, str], ...]
    gauge: str
    residuals: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)

    @property
    def chi2_per_dof(self) -> float:
        return self.chi2 / self.dof if self.dof > 0 else math.nan

    def dm_std(self, dm: str) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.dm_covariance[dm]), 0.0, None))


# --------------------------------------------------------------------- forward model


def decompose(amap: AffineMap) -> Misregistration:
    """The Misregistration whose ``dm_to_beam`` is ``amap``: ``A = R(rot)·S``, ``S``
    symmetric (polar decomposition, rotation in (−π, π]); fields from ``A``, ``b``."""
    a = amap.a
    rot = math.atan2(a[1, 0] - a[0, 1], a[0, 0] + a[1, 1])
    s = rotation_matrix(-rot) @ a
    m = Misregistration(
        shift_x_m=float(amap.b[0]),
        shift_y_m=float(amap.b[1]),
        rotation_rad=rot,
        magnification=0.5 * (s[0, 0] + s[1, 1]) - 1.0,
        anamorphosis_0=0.5 * (s[0, 0] - s[1, 1]),
        anamorphosis_45=0.5 * (s[0, 1] + s[1, 0]),
    )
    return m


def effective_misregistration(
    dm: Misregistration,
    pupil: WFSPupil,
    theta_x: float,
    theta_y: float,
    source_range: float,
    distance: float,
) -> Misregistration:
    """``G = (C ∘ W⁻¹ ∘ C⁻¹) ∘ F``: DM ``dm`` as seen by a WFS with pupil error ``pupil``
    through the cone of a source at ``(θ, H)`` onto the plane at ``distance`` [m]."""
    cone = pupil_to_plane(theta_x, theta_y, source_range, distance)
    w_dm = cone.compose(pupil.pupil_map().inverse()).compose(cone.inverse())
    return decompose(w_dm.compose(dm.dm_to_beam()))


def pair_model(
    dm: Misregistration,
    pupil: WFSPupil,
    theta_x: float,
    theta_y: float,
    source_range: float,
    distance: float,
    dm_names: Sequence[str],
    observed: Sequence[str],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Predicted pair vector (over ``observed``) and its Jacobians by central differences
    with respect to the DM parameters ``dm_names`` and the WFS :data:`WFS_PARAMETERS`."""

    def g(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        m = effective_misregistration(
            with_vector(dm, dm_names, a),
            WFSPupil.from_values(b),
            theta_x,
            theta_y,
            source_range,
            distance,
        )
        return vector(m, observed)

    a0 = vector(dm, dm_names)
    b0 = pupil.values()
    y0 = g(a0, b0)
    ja = np.empty((len(observed), len(dm_names)))
    for i, n in enumerate(dm_names):
        h = _step(n)
        e = np.zeros(len(dm_names))
        e[i] = h
        ja[:, i] = (g(a0 + e, b0) - g(a0 - e, b0)) / (2 * h)
    jb = np.empty((len(observed), len(WFS_PARAMETERS)))
    for i, n in enumerate(WFS_PARAMETERS):
        h = _step(n)
        e = np.zeros(len(WFS_PARAMETERS))
        e[i] = h
        jb[:, i] = (g(a0, b0 + e) - g(a0, b0 - e)) / (2 * h)
    return y0, ja, jb


def _step(name: str) -> float:
    return _STEP["shift"] if name.startswith("shift") else _STEP["angle"]


# ---------------------------------------------------------------------- combination


@dataclass(frozen=True)
class _Pair:
    est: PairEstimate
    theta_x: float
    theta_y: float
    source_range: float
    distance: float
    weight: np.ndarray  # inverse covariance
    observed: tuple[str, ...]
    y: np.ndarray


def _inverse_covariance(c: np.ndarray, where: str) -> np.ndarray:
    c = np.asarray(c, dtype=float)
    if not np.all(np.isfinite(c)):
        raise CombinationError(f"{where}: non-finite covariance")
    c = 0.5 * (c + c.T)
    w, v = np.linalg.eigh(c)
    if w.min() <= 0.0 or w.min() <= 1e-14 * w.max():
        raise CombinationError(f"{where}: covariance not positive definite (eigenvalues {w})")
    return (v / w) @ v.T


def combine_pairs(
    cfg: SystemConfig,
    estimates: Sequence[PairEstimate],
    zenith_angle_deg: float | None = None,
    *,
    estimate_wfs: bool = True,
    rtol: float = 1e-6,
    max_iterations: int = 10,
) -> CombinedEstimate:
    """Combine SPRINT pair estimates into per-DM and per-WFS mis-registrations.

    Invalid estimates (``valid`` False), pairs of unknown WFS/DM names and pairs with a
    non-positive-definite covariance are skipped and listed in ``skipped``. Raises
    :class:`CombinationError` when nothing is left. See the module docstring for the
    model, the gauge and the degeneracies (``rtol``: the relative singular-value
    threshold below which a combination is unobservable).
    """
    dms_cfg = {d.name: d for d in cfg.dms}
    wfs_cfg = {w.name: w for w in cfg.wfs}
    pairs: list[_Pair] = []
    skipped: list[tuple[str, str, str]] = []
    for e in estimates:
        if not e.valid:
            skipped.append((e.wfs, e.dm, e.reason or "invalid"))
            continue
        if e.dm not in dms_cfg or e.wfs not in wfs_cfg:
            skipped.append((e.wfs, e.dm, "unknown WFS or DM in this configuration"))
            continue
        if any((p.est.wfs, p.est.dm) == (e.wfs, e.dm) for p in pairs):
            skipped.append((e.wfs, e.dm, "duplicate pair (first one used)"))
            continue
        try:
            weight = _inverse_covariance(e.covariance, f"pair {e.wfs}/{e.dm}")
            if weight.shape != (len(e.parameters),) * 2:
                raise CombinationError(
                    f"pair {e.wfs}/{e.dm}: covariance {weight.shape} for {len(e.parameters)} "
                    "parameters"
                )
        except CombinationError as exc:
            skipped.append((e.wfs, e.dm, str(exc)))
            continue
        src = derived.wfs_source(cfg, wfs_cfg[e.wfs], zenith_angle_deg)
        pairs.append(
            _Pair(
                e,
                src.theta_x,
                src.theta_y,
                src.range_m,
                dms_cfg[e.dm].conjugation_m,
                weight,
                tuple(e.parameters),
                e.values,
            )
        )
    if not pairs:
        raise CombinationError("no valid pair estimate to combine")

    # --- unknowns: per-DM parameters (union of the pairs', config order), per-WFS pupils
    order = list(FIELD)
    dm_names = [d for d in dms_cfg if any(p.est.dm == d for p in pairs)]
    dm_pars: dict[str, tuple[str, ...]] = {}
    dm_base: dict[str, Misregistration] = {}
    for d in dm_names:
        own = [p for p in pairs if p.est.dm == d]
        dm_pars[d] = tuple(n for n in order if any(n in p.observed for p in own))
        dm_base[d] = own[0].est.misregistration
    seen_by: dict[str, set[str]] = {
        d: {p.est.wfs for p in pairs if p.est.dm == d} for d in dm_names
    }
    wfs_all = [w for w in wfs_cfg if any(p.est.wfs == w for p in pairs)]
    wfs_est = (
        [w for w in wfs_all if any(w in s and len(s) > 1 for s in seen_by.values())]
        if estimate_wfs
        else []
    )
    names: list[str] = []
    scale: list[float] = []
    radius = 0.5 * cfg.telescope.diameter_m
    slot_dm: dict[str, slice] = {}
    for d in dm_names:
        slot_dm[d] = slice(len(names), len(names) + len(dm_pars[d]))
        for n in dm_pars[d]:
            names.append(f"{d}.{n}")
            scale.append(radius if n.startswith("shift") else 1.0)
    n_dm_total = len(names)
    slot_wfs: dict[str, slice] = {}
    for w in wfs_est:
        slot_wfs[w] = slice(len(names), len(names) + len(WFS_PARAMETERS))
        for n in WFS_PARAMETERS:
            names.append(f"{w}.{n}")
            scale.append(radius if n.startswith("shift") else 1.0)
    n_par = len(names)
    sc = np.asarray(scale)

    # --- initial point: per-DM weighted combination of its pairs, WFS pupils zero
    x = np.zeros(n_par)
    for d in dm_names:
        npd = len(dm_pars[d])
        nm = np.zeros((npd, npd))
        rhs = np.zeros(npd)
        for p in pairs:
            if p.est.dm != d:
                continue
            sel = np.zeros((len(p.observed), npd))
            for i, n in enumerate(p.observed):
                sel[i, dm_pars[d].index(n)] = 1.0
            nm += sel.T @ p.weight @ sel
            rhs += sel.T @ p.weight @ p.y
        x[slot_dm[d]] = np.linalg.lstsq(nm, rhs, rcond=None)[0]

    def unpack(xv: np.ndarray) -> tuple[dict[str, Misregistration], dict[str, WFSPupil]]:
        dmv = {d: with_vector(dm_base[d], dm_pars[d], xv[slot_dm[d]]) for d in dm_names}
        wv = {w: WFSPupil.from_values(xv[slot_wfs[w]]) for w in wfs_est}
        return dmv, wv

    def linearise(xv: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """Whitened residual r, whitened Jacobian (scaled units), χ²."""
        dmv, wv = unpack(xv)
        rows, res = [], []
        for p in pairs:
            pupil = wv.get(p.est.wfs, WFSPupil())
            y0, ja, jb = pair_model(
                dmv[p.est.dm],
                pupil,
                p.theta_x,
                p.theta_y,
                p.source_range,
                p.distance,
                dm_pars[p.est.dm],
                p.observed,
            )
            j = np.zeros((len(p.observed), n_par))
            j[:, slot_dm[p.est.dm]] = ja
            if p.est.wfs in slot_wfs:
                j[:, slot_wfs[p.est.wfs]] = jb
            lw = np.linalg.cholesky(p.weight).T  # Lᵀ L = W
            d_y = _difference(p.y, y0, p.observed)
            rows.append(lw @ j * sc)
            res.append(lw @ d_y)
        jw = np.vstack(rows)
        rw = np.concatenate(res)
        return rw, jw, float(rw @ rw)

    def null_space(jw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Singular values (descending, padded with zeros to n_par), null and range bases."""
        _, s, vt = np.linalg.svd(jw, full_matrices=True)
        sv = np.zeros(n_par)
        sv[: len(s)] = s
        null = sv <= rtol * (sv.max() if sv.size else 0.0)
        return sv, vt.T[:, null], vt.T[:, ~null]

    def gauge(xs: np.ndarray, v0: np.ndarray) -> np.ndarray:
        """Projection matrix P (scaled units): x → x + V0 c, c minimising ‖x_WFS‖."""
        p = np.eye(n_par)
        if v0.shape[1] == 0 or not wfs_est:
            # no WFS freedom: minimum norm overall (the SVD solution already is)
            return p
        v0w = v0[n_dm_total:, :]
        # c = −pinv(V0_W) x_W ; pure-DM null directions get c = 0 via the pseudo-inverse
        g = -np.linalg.pinv(v0w, rcond=1e-8)
        p[:, n_dm_total:] += v0 @ g
        return p

    # --- Gauss–Newton in scaled units
    z = x / sc
    for _ in range(max_iterations):
        rw, jw, chi2 = linearise(z * sc)
        sv, v0, v1 = null_space(jw)
        # minimum-norm step in the observable subspace
        step = np.linalg.lstsq(jw @ v1, rw, rcond=None)[0]
        dz = v1 @ step
        z = gauge(z, v0) @ (z + dz)
        if np.max(np.abs(dz)) < 1e-12:
            break
    rw, jw, chi2 = linearise(z * sc)
    sv, v0, v1 = null_space(jw)
    pg = gauge(z, v0)
    z = pg @ z

    # --- covariance of the gauged solution (scaled → SI)
    jv = jw @ v1
    n_inv = v1 @ np.linalg.inv(jv.T @ jv) @ v1.T if v1.shape[1] else np.zeros((n_par, n_par))
    cov_s = pg @ n_inv @ pg.T
    cov = cov_s * np.outer(sc, sc)
    x = z * sc

    # --- degeneracies
    smax = float(sv.max()) if sv.size else 0.0
    degen = []
    for vec in _simple_basis(v0, n_dm_total):
        si = vec * sc
        s_k = float(np.linalg.norm(jw @ vec))
        degen.append(
            Degeneracy(
                _describe(names, si, n_dm_total, pairs, dm_names),
                s_k,
                s_k / smax if smax > 0 else math.nan,
                {n: float(v) for n, v in zip(names, si, strict=True) if abs(v) > 1e-12},
            )
        )

    n_obs = sum(len(p.observed) for p in pairs)
    rank = int(v1.shape[1])
    dmv, wv = unpack(x)
    residuals = {}
    for p in pairs:
        pred = effective_misregistration(
            dmv[p.est.dm],
            wv.get(p.est.wfs, WFSPupil()),
            p.theta_x,
            p.theta_y,
            p.source_range,
            p.distance,
        )
        residuals[(p.est.wfs, p.est.dm)] = p.y - vector(pred, p.observed)
    wfs_out = {w: wv.get(w, WFSPupil()) for w in wfs_all}
    wfs_cov = {
        w: (cov[slot_wfs[w], slot_wfs[w]] if w in slot_wfs else np.zeros((4, 4))) for w in wfs_all
    }
    return CombinedEstimate(
        dms=dmv,
        dm_parameters=dm_pars,
        dm_covariance={d: cov[slot_dm[d], slot_dm[d]] for d in dm_names},
        wfs=wfs_out,
        wfs_estimated=tuple(wfs_est),
        wfs_covariance=wfs_cov,
        names=tuple(names),
        covariance=cov,
        degeneracies=tuple(degen),
        singular_values=sv,
        chi2=chi2,
        dof=n_obs - rank,
        used=tuple((p.est.wfs, p.est.dm) for p in pairs),
        skipped=tuple(skipped),
        gauge=(
            "minimum norm of the WFS pupil parameters (shifts scaled by the pupil radius) "
            "within the null space; degenerate combinations are attributed to the DMs"
            if wfs_est
            else "WFS pupils fixed at zero (not estimated)"
        ),
        residuals=residuals,
    )


def _simple_basis(v0: np.ndarray, n_dm: int) -> list[np.ndarray]:
    """Unit vectors spanning the null space ``v0``, each with one dominant component.

    The basis of an SVD null space is arbitrary within it; for a readable and
    reproducible description it is changed so that each vector has a unit component on
    one pivot parameter and none on the other pivots, then normalised and signed so that
    its largest WFS (else DM) component is positive. The pivots are chosen greedily in a
    **fixed order** (WFS parameters first, then the DMs', each in ``names`` order): a
    parameter becomes a pivot when its row of ``v0`` keeps at least
    :data:`PIVOT_RTOL` of the largest row norm once the rows of the pivots already chosen
    are projected out. The result depends only on the null space, not on the basis the
    SVD returned (no pivoting order decided by rounding between equal candidates).
    """
    k = v0.shape[1]
    if k == 0:
        return []
    rows = np.arange(v0.shape[0])
    order = np.concatenate([rows[n_dm:], rows[:n_dm]])  # WFS parameters first
    scale = float(np.max(np.linalg.norm(v0, axis=1)))
    pivots: list[int] = []
    q = np.zeros((k, 0))  # orthonormal basis of the chosen rows
    for i in order:
        r = v0[i] - q @ (q.T @ v0[i])
        nr = float(np.linalg.norm(r))
        if nr >= PIVOT_RTOL * scale:
            pivots.append(int(i))
            q = np.column_stack([q, r / nr])
            if len(pivots) == k:
                break
    basis = v0 @ np.linalg.inv(v0[pivots, :]) if len(pivots) == k else v0
    out = []
    for j in range(basis.shape[1]):
        v = basis[:, j]
        v = np.where(np.abs(v) < 1e-9 * np.max(np.abs(v)), 0.0, v)
        v = v / np.linalg.norm(v)
        lead = v[n_dm:] if np.any(v[n_dm:]) else v
        if lead[int(np.argmax(np.abs(lead)))] < 0:
            v = -v
        out.append(v)
    return out


def _difference(y: np.ndarray, y0: np.ndarray, observed: Sequence[str]) -> np.ndarray:
    """``y − y0`` with rotation differences wrapped into [−π, π)."""
    d = np.asarray(y, dtype=float) - y0
    for i, n in enumerate(observed):
        if n == "rotation":
            d[i] = (d[i] + math.pi) % (2.0 * math.pi) - math.pi
    return d


def _describe(
    names: Sequence[str],
    si: np.ndarray,
    n_dm: int,
    pairs: Sequence[_Pair],
    dm_names: Sequence[str],
) -> str:
    """A human description of the null vector ``si`` (SI components over ``names``)."""
    tol = 1e-6 * float(np.max(np.abs(si)))
    comps = {n: float(v) for n, v in zip(names, si, strict=True) if abs(v) > tol}
    wfs_part = {n: v for n, v in comps.items() if names.index(n) >= n_dm}
    dm_part = {n: v for n, v in comps.items() if names.index(n) < n_dm}
    if wfs_part:
        kinds = {n.split(".", 1)[1] for n in wfs_part}
        vals = np.array(list(wfs_part.values()))
        if len(kinds) == 1 and np.allclose(vals, vals[0], rtol=1e-3):
            kind = kinds.pop()
            ref = vals[0]
            who = sorted({n.split(".", 1)[0] for n in wfs_part})
            all_wfs = len(who) == len({p.est.wfs for p in pairs} & set(who)) and len(who) > 1
            lead = (
                f"common {kind} of all WFS pupils ({', '.join(who)}) by δ"
                if all_wfs
                else f"common {kind} of WFS pupils {', '.join(who)} by δ"
            )
            if dm_part:
                terms = ", ".join(f"{n} by {v / ref:.4g}·δ" for n, v in dm_part.items())
                kinds_dm = {n.split(".", 1)[1] for n in dm_part}
                dms_in = {n.split(".", 1)[0] for n in dm_part}
                if kind.startswith("shift") and kinds_dm == {kind} and dms_in == set(dm_names):
                    return f"{lead} with every DM shifted by k_d·δ ({terms})"
                return f"{lead} with {terms}"
            return lead
        ref = max(wfs_part.values(), key=abs)
    else:
        ref = max(dm_part.values(), key=abs)
    terms = " + ".join(f"{v / ref:.4g}·{n}" for n, v in comps.items())
    return f"δ × ({terms})"
