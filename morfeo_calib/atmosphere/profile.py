"""Compression of a Cn² profile onto the reconstruction layers.

Geometry
    Profile heights ``h_i`` are vertical above the site; reconstruction layers sit at
    fixed distances ``d_l`` along the line of sight (seed "Reconstruction Reference
    System"). Profile layers are first placed on the line of sight, ``z_i = h_i · X``
    with the airmass ``X = 1/cos ζ``, and then compressed.

Method (linear split in distance)
    A profile layer at ``z_i`` between two neighbouring reconstruction layers
    ``d_l ≤ z_i ≤ d_{l+1}`` gives ``f_i (d_{l+1} − z_i)/(d_{l+1} − d_l)`` to ``d_l`` and
    the rest to ``d_{l+1}``. Each split conserves the layer's weight and its first
    moment (``Σ_l S_li = 1`` and ``Σ_l S_li d_l = z_i``), so the compressed profile has
    the same total Cn² (hence the same total r0) and the same Cn²-weighted mean distance
    as the original. A profile layer outside ``[d_min, d_max]`` goes wholly to the
    nearest end layer: the total is still conserved but the mean distance then is not
    (no non-negative split can put weight beyond the end layers); the clamped weight is
    reported in :attr:`CompressedProfile.clamped_fraction`.

Winds
    Per reconstruction layer, with the split weights ``c_li = S_li f_i``: the speed is
    the ``5/3``-moment average ``(Σ c_li v_i^{5/3} / Σ c_li)^{3/5}`` (which conserves
    each layer's contribution to the coherence-time integral ``∫ Cn² v^{5/3}``), and the
    direction that of ``Σ c_li v_i^{5/3} (cos θ_i, sin θ_i)``. Directions keep the
    configuration's convention (angle from +x towards +y).

Effective r0
    A layer carrying the fraction ``f_l`` of the total Cn² (``Σ f = 1`` after
    normalisation) has ``r0_l = r0 · f_l^(−3/5)``, so that ``Σ r0_l^(−5/3) = r0^(−5/3)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CompressedProfile:
    """A profile compressed onto reconstruction layers (distances along the line of sight).

    ``split[l, i]`` is the share of profile layer ``i`` given to layer ``l``.
    """

    distances_m: np.ndarray
    fractions: np.ndarray
    wind_speed_m_s: np.ndarray
    wind_direction_rad: np.ndarray
    split: np.ndarray
    source_distances_m: np.ndarray
    source_fractions: np.ndarray

    @property
    def total(self) -> float:
        return float(self.fractions.sum())

    @property
    def mean_distance_m(self) -> float:
        """Cn²-weighted mean distance of the compressed profile [m]."""
        return float(self.fractions @ self.distances_m / self.fractions.sum())

    @property
    def source_mean_distance_m(self) -> float:
        """Cn²-weighted mean line-of-sight distance of the original profile [m]."""
        return float(self.source_fractions @ self.source_distances_m / self.source_fractions.sum())

    @property
    def clamped_fraction(self) -> float:
        """Fraction of the Cn² lying outside the span of the reconstruction layers."""
        lo, hi = self.distances_m.min(), self.distances_m.max()
        out = (self.source_distances_m < lo) | (self.source_distances_m > hi)
        return float(self.source_fractions[out].sum() / self.source_fractions.sum())


def line_of_sight_distances(heights_m, airmass: float) -> np.ndarray:
    """Vertical heights → distances along the line of sight [m]: ``h · X``."""
    if airmass < 1.0:
        raise ValueError(f"airmass must be ≥ 1, got {airmass}")
    return np.asarray(heights_m, dtype=float) * airmass


def split_matrix(source_distances_m, layer_distances_m) -> np.ndarray:
    """Linear-in-distance split ``S`` (n_layers, n_source); see the module docstring."""
    z = np.asarray(source_distances_m, dtype=float)
    d = np.asarray(layer_distances_m, dtype=float)
    if d.ndim != 1 or d.size == 0:
        raise ValueError("need at least one reconstruction layer")
    order = np.argsort(d, kind="stable")
    ds = d[order]
    if np.any(np.diff(ds) <= 0):
        raise ValueError("reconstruction layer distances must be distinct")
    s_sorted = np.zeros((d.size, z.size))
    cols = np.arange(z.size)
    if d.size == 1:
        s_sorted[0] = 1.0
    else:
        zc = np.clip(z, ds[0], ds[-1])
        k = np.clip(np.searchsorted(ds, zc, side="right") - 1, 0, d.size - 2)
        t = (zc - ds[k]) / (ds[k + 1] - ds[k])
        s_sorted[k, cols] += 1.0 - t
        s_sorted[k + 1, cols] += t
    s = np.empty_like(s_sorted)
    s[order] = s_sorted
    return s


def compress_profile(
    heights_m,
    cn2_fractions,
    layer_distances_m,
    airmass: float,
    wind_speed_m_s=None,
    wind_direction_deg=None,
) -> CompressedProfile:
    """Compress a profile (vertical heights) onto layers at line-of-sight distances."""
    f = np.asarray(cn2_fractions, dtype=float)
    z = line_of_sight_distances(heights_m, airmass)
    if f.shape != z.shape or np.any(f < 0) or f.sum() <= 0:
        raise ValueError("need one non-negative Cn² fraction per height, with a positive sum")
    s = split_matrix(z, layer_distances_m)
    c = s * f[None, :]
    fractions = c.sum(axis=1)
    n = len(fractions)
    speed = np.zeros(n)
    direction = np.zeros(n)
    if wind_speed_m_s is not None:
        v = np.asarray(wind_speed_m_s, dtype=float)
        th = np.deg2rad(np.zeros_like(v) if wind_direction_deg is None else wind_direction_deg)
        v53 = v ** (5.0 / 3.0)
        num = c @ v53
        ok = fractions > 0
        speed[ok] = (num[ok] / fractions[ok]) ** 0.6
        vx, vy = c @ (v53 * np.cos(th)), c @ (v53 * np.sin(th))
        direction[ok] = np.arctan2(vy[ok], vx[ok])
    return CompressedProfile(
        distances_m=np.asarray(layer_distances_m, dtype=float),
        fractions=fractions,
        wind_speed_m_s=speed,
        wind_direction_rad=direction,
        split=s,
        source_distances_m=z,
        source_fractions=f,
    )


def layer_r0(r0_m: float, fractions) -> np.ndarray:
    """Effective Fried parameter of each layer [m]: ``r0 · (f_l/Σf)^(−3/5)`` (inf if 0)."""
    f = np.asarray(fractions, dtype=float)
    w = f / f.sum()
    with np.errstate(divide="ignore"):
        return np.where(w > 0, r0_m * w ** (-0.6), np.inf)


def combined_r0(r0_layers) -> float:
    """Total Fried parameter of independent layers: ``(Σ r0_l^(−5/3))^(−3/5)``."""
    r = np.asarray(r0_layers, dtype=float)
    return float(np.sum(r ** (-5.0 / 3.0)) ** -0.6)


def compress_config_profile(cfg, zenith_angle_deg: float | None = None) -> CompressedProfile:
    """The configured profile compressed onto the configured reconstruction layers."""
    from morfeo_calib.config import derived

    atm = cfg.atmosphere
    return compress_profile(
        atm.heights_m,
        atm.cn2_fractions,
        [ly.distance_m for ly in cfg.reconstruction],
        derived.airmass(cfg, zenith_angle_deg),
        atm.wind_speed_m_s,
        atm.wind_direction_deg,
    )
