"""LO reconstructor: global tip-tilt, plate scale, field rotation and focus from the LO WFS.

Modes (:data:`LO_MODES`, this order) and units; θ = (θx, θy) [rad] is the NGS direction
and ``t(θ)`` the wavefront tilt [rad] (OPD gradient) seen in that direction:

* ``tip``, ``tilt``: ``t = (a, 0)``, ``(0, b)`` [rad];
* ``magnification``, ``anamorphosis0``, ``anamorphosis45``: ``t = M θ`` with the matrices of
  :data:`~morfeo_calib.modes.plate_scale.PLATE_SCALE_TILT` [dimensionless, rad/rad];
* ``rotation``: ``t = ω (−θy, θx)`` [rad/rad], positive from +x towards +y;
* ``focus``: Noll Z4 on the telescope pupil radius, [m RMS].

Interaction matrix (analytic, geometric SH model): a full-aperture LO WFS (1 lenslet)
measures its line-of-sight tilt (2 slopes); a 2×2 (or n×n) LO WFS measures in each valid
subaperture the tilt plus the focus gradient ``4√3 (x, y)/R²`` averaged over the
illuminated part of the subaperture (telescope pupil with spiders, 16×16 samples per
subaperture). Slopes are in lenslet axes (the pupil gradient rotated by −lenslet
rotation), x slopes then y slopes, valid subapertures row-major; sensors stacked in config
order.

Observability (SVD rank, checked in the tests): the tilt field is affine in θ, ``c + Aθ``
with ``A`` a general 2×2 (magnification, two anamorphoses, rotation). One NGS gives
tip-tilt (+ focus on the 2×2); two NGS give tip-tilt + magnification + rotation
(``Aθ`` restricted to scaled rotations ``mI + ωJ`` is fixed by one baseline Δθ ≠ 0 for
any orientation, while the anamorphoses are then dependent); three non-aligned NGS give all
seven modes when one of them is the 2×2. The greedy priority order is tip, tilt, focus,
magnification, rotation, anamorphosis0, anamorphosis45.

Weights: inverse slope noise variances from
:func:`morfeo_calib.sensors.noise.wfs_slope_noise` (``noise=True``) or unit weights.
"""

from __future__ import annotations

import math

import numpy as np

from morfeo_calib.config import derived
from morfeo_calib.config.models import SystemConfig, WavefrontSensor
from morfeo_calib.modes.low_order import low_order_commands
from morfeo_calib.modes.planes import dm_model
from morfeo_calib.modes.plate_scale import PLATE_SCALE_TILT, plate_scale_commands, plate_scale_dms
from morfeo_calib.multirate.lut import (
    ReconstructorLUT,
    build_lut,
    dc_weights,
    reduced_reconstructor,
)
from morfeo_calib.sensors.noise import wfs_slope_noise

LO_MODES: tuple[str, ...] = (
    "tip",
    "tilt",
    "magnification",
    "anamorphosis0",
    "anamorphosis45",
    "rotation",
    "focus",
)
LO_PRIORITY: tuple[int, ...] = (0, 1, 6, 2, 5, 3, 4)
_ROTATION = np.array([[0.0, -1.0], [1.0, 0.0]])


def lo_sensors(cfg: SystemConfig) -> list[WavefrontSensor]:
    """The LO WFS of the configuration, in config order."""
    return [w for w in cfg.wfs if w.kind == "lo"]


def _field_tilts(theta: np.ndarray) -> np.ndarray:
    """(2, 6) tilt [rad] per unit of the six tilt-like modes at direction θ."""
    cols = [np.array([1.0, 0.0]), np.array([0.0, 1.0])]
    cols += [PLATE_SCALE_TILT[n] @ theta for n in LO_MODES[2:5]]
    cols.append(_ROTATION @ theta)
    return np.column_stack(cols)


def _focus_gradients(cfg: SystemConfig, wfs: WavefrontSensor, samples: int = 16) -> np.ndarray:
    """(n_valid, 2) mean pupil-frame gradient [rad per m RMS of Z4] per valid subaperture."""
    grid = derived.lenslet_grid(cfg, wfs)
    valid = derived.valid_subaperture_map(cfg, wfs)
    pupil = derived.pupil(cfg)
    r = 0.5 * cfg.telescope.diameter_m
    uc, vc = grid.centres_local()
    sub = ((np.arange(samples) + 0.5) / samples - 0.5) * grid.pitch
    su, sv = np.meshgrid(sub, sub)
    out = []
    for u0, v0 in zip(uc[valid], vc[valid], strict=True):
        x, y = grid.to_pupil(u0 + su, v0 + sv)
        t = pupil.transmission(x, y).astype(float)
        if t.sum() == 0:
            t = np.ones_like(t)
        k = 4.0 * math.sqrt(3.0) / r**2
        out.append([k * (t * x).sum() / t.sum(), k * (t * y).sum() / t.sum()])
    return np.array(out)


def lo_wfs_interaction(cfg: SystemConfig, wfs: WavefrontSensor) -> np.ndarray:
    """``D[slope, mode]`` (n_slopes, 7) of one LO WFS (module docstring for units)."""
    src = derived.wfs_source(cfg, wfs)
    tilts = _field_tilts(np.array([src.theta_x, src.theta_y]))
    rot = math.radians(wfs.lenslet_rotation_deg)
    c, s = math.cos(rot), math.sin(rot)
    to_lenslet = np.array([[c, s], [-s, c]])  # pupil → lenslet axes
    if wfs.n_subap == 1:
        g = np.zeros((1, 2))
    else:
        g = _focus_gradients(cfg, wfs)
    n = len(g)
    tl = to_lenslet @ tilts
    gl = g @ to_lenslet.T
    d = np.zeros((2 * n, len(LO_MODES)))
    d[:n, :6] = tl[0]
    d[n:, :6] = tl[1]
    if wfs.n_subap > 1:
        d[:n, 6] = gl[:, 0]
        d[n:, 6] = gl[:, 1]
    return d


def lo_interaction(cfg: SystemConfig) -> tuple[np.ndarray, list[slice]]:
    """Stacked ``D[slope, mode]`` of the LO WFS and each sensor's row slice."""
    blocks = [lo_wfs_interaction(cfg, w) for w in lo_sensors(cfg)]
    if not blocks:
        raise ValueError("the configuration has no LO WFS")
    edges = np.cumsum([0] + [len(b) for b in blocks])
    return np.vstack(blocks), [
        slice(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True)
    ]


def lo_slope_noises(cfg: SystemConfig) -> list:
    """Each LO WFS's :class:`~morfeo_calib.sensors.noise.SlopeNoise` (config order)."""
    return [wfs_slope_noise(cfg, w) for w in lo_sensors(cfg)]


def weights_from_noises(noises) -> np.ndarray:
    """Slope weights [rad⁻²] (x slopes then y slopes per sensor) of ``lo_slope_noises``."""
    parts = []
    for sn in noises:
        parts += [1.0 / sn.xx, 1.0 / sn.yy]
    return np.concatenate(parts)


def tip_tilt_variances_from_noises(noises) -> np.ndarray:
    """Line-of-sight tip-tilt noise variances [rad²] of ``lo_slope_noises``
    (:func:`lo_tip_tilt_variances`)."""
    return np.array(
        [0.5 * (1.0 / np.sum(1.0 / sn.xx) + 1.0 / np.sum(1.0 / sn.yy)) for sn in noises]
    )


def lo_weights(cfg: SystemConfig, noise: bool = True) -> np.ndarray:
    """Slope weights: inverse noise variances [rad⁻²] (``noise``) or ones."""
    sensors = lo_sensors(cfg)
    if not noise:
        return np.ones(sum(2 * derived.n_valid_subapertures(cfg, w) for w in sensors))
    return weights_from_noises(lo_slope_noises(cfg))


def lo_tip_tilt_variances(cfg: SystemConfig) -> np.ndarray:
    """Noise variance [rad²] of each LO WFS's line-of-sight tip-tilt (config order).

    Tip-tilt of a sensor = mean of its x (and y) slopes; its variance is
    ``½ (1/Σ 1/σx² + 1/Σ 1/σy²)`` over its valid subapertures.
    """
    return tip_tilt_variances_from_noises(lo_slope_noises(cfg))


def lo_dc_weights(cfg: SystemConfig, validity: tuple[bool, ...], noise: bool = True) -> np.ndarray:
    """Weights (sum 1) of the tip-tilt DC average over all valid LO sensors.

    Inverse tip-tilt noise variances (:func:`lo_tip_tilt_variances`, ``noise``) or equal
    weights; see :func:`morfeo_calib.multirate.lut.dc_weights`. Applied to the sensors'
    line-of-sight tip-tilts regardless of their frame rates (no 10× rule for the DC).
    """
    return dc_weights(validity, lo_tip_tilt_variances(cfg) if noise else None)


def lo_reconstructor(
    cfg: SystemConfig, validity: tuple[bool, ...] | None = None, noise: bool = True
) -> tuple[np.ndarray, tuple[int, ...]]:
    """``(R[mode, slope], observed modes)`` for the LO sensors valid in ``validity``."""
    d, slices = lo_interaction(cfg)
    v = (True,) * len(slices) if validity is None else tuple(validity)
    return reduced_reconstructor(d, slices, v, lo_weights(cfg, noise), LO_PRIORITY)


def lo_lut(cfg: SystemConfig, noise: bool = True) -> ReconstructorLUT:
    """LUT over the ``2^N − 1`` LO validity patterns, with the 10× multi-rate rule."""
    d, slices = lo_interaction(cfg)
    rates = [w.frame_rate_hz for w in lo_sensors(cfg)]
    return build_lut(d, slices, lo_weights(cfg, noise), LO_PRIORITY, rates_hz=rates)


def lo_to_dm_commands(cfg: SystemConfig) -> dict[str, np.ndarray]:
    """Combiner ``C[dm_command, lo_mode]`` per DM [m of OPD per unit of LO mode].

    tip/tilt → Noll Z2/Z3 on M4 (the lowest DM; coefficient ``t R/2`` on its meta-pupil
    radius ``R``); focus → Z4 on M4 with the same curvature as on the telescope pupil
    (coefficient ``f R²/R_tel²``); plate scale → :func:`plate_scale_commands`. Field
    rotation is a curl (antisymmetric tilt field), which no stack of DM phases can produce
    (their tilt fields have a symmetric Jacobian): its column is zero — it belongs to the
    derotator.
    """
    low, _ = plate_scale_dms(cfg)
    out = {d.name: np.zeros((dm_model(cfg, d.name).n_actuators, len(LO_MODES))) for d in cfg.dms}
    ps = plate_scale_commands(cfg)
    for name, c in ps.items():
        out[name][:, 2:5] = c
    m4 = dm_model(cfg, low)
    r = 0.5 * m4.metapupil_m
    r_tel = 0.5 * cfg.telescope.diameter_m
    z = low_order_commands(
        ["tip", "tilt", "focus"], m4.positions, m4.influence, m4.metapupil_m, m4.inner_diameter_m
    )
    out[low][:, 0] += z[:, 0] * r / 2.0
    out[low][:, 1] += z[:, 1] * r / 2.0
    out[low][:, 6] += z[:, 2] * (r / r_tel) ** 2
    return out
