"""Plate-scale modes as DM commands: a quadratic on the highest DM undone on the lowest.

Conventions (DESIGN.md): SI, OPD in metres, directions (θx, θy) in radians, x along array
axis 1 and y along axis 0.

Derivation. A quadratic OPD ``a·q(x, y)`` on a plane at distance ``h`` is seen from an
(NGS) direction θ at pupil point ``x`` as ``a·q(x + θh)``. For the three quadratics

* magnification  ``q_m  = x² + y²``  → ``a q_m(x + θh)  = a q_m(x) + 2ah (θx x + θy y) + c``,
* anamorphosis 0 ``q_a0 = x² − y²``  → ``a q_a0(x) + 2ah (θx x − θy y) + c``,
* anamorphosis 45 ``q_a45 = 2xy``    → ``a q_a45(x) + 2ah (θy x + θx y) + c``,

(``c`` a piston). Putting ``+a q`` on the highest-conjugated DM (distance ``h_hi``) and
``−a q`` on the lowest-conjugated one (``h_lo``, M4), the quadratic cancels in every
direction and the net OPD is the tilt (gradient, rad) ``t(θ) = 2a(h_hi − h_lo) · Mθ`` with
``M = I``, ``diag(1, −1)`` and ``[[0, 1], [1, 0]]`` respectively, plus piston.

Normalisation: one unit of a plate-scale mode is a *dimensionless* tilt-per-field-angle
gain of 1 (rad of wavefront tilt per rad of field angle, i.e. 1″ of tilt per 1″ of field
offset), so ``a = 1 / (2 (h_hi − h_lo))`` [m⁻¹]. Mode order: ``magnification``,
``anamorphosis0``, ``anamorphosis45``; tilts of 1 unit at θ: ``(θx, θy)``,
``(θx, −θy)``, ``(θy, θx)``.

On each DM's meta-pupil disc of radius ``R`` the quadratic is a Noll Zernike (plus
piston, dropped): ``a r² = a R²/(2√3) Z4``, ``a(x² − y²) = a R²/√6 Z6``,
``2a xy = a R²/√6 Z5``; the commands are the least-squares IF fits of those Zernikes
(:func:`morfeo_calib.modes.low_order.low_order_commands`). DMs in between get zero.
"""

from __future__ import annotations

import math

import numpy as np

from morfeo_calib.config.models import SystemConfig
from morfeo_calib.modes.low_order import low_order_commands
from morfeo_calib.modes.planes import PlaneModel, dm_model

PLATE_SCALE_MODES: tuple[str, ...] = ("magnification", "anamorphosis0", "anamorphosis45")

#: (Zernike name in :data:`~morfeo_calib.modes.low_order.LOW_ORDER_NOLL`, Z coeff per a R²)
_ZERNIKE_OF = {
    "magnification": ("focus", 1.0 / (2.0 * math.sqrt(3.0))),
    "anamorphosis0": ("astig0", 1.0 / math.sqrt(6.0)),
    "anamorphosis45": ("astig45", 1.0 / math.sqrt(6.0)),
}

#: Field-tilt matrices ``M``: one unit of mode k gives the tilt ``M_k θ`` [rad] at θ [rad].
PLATE_SCALE_TILT = {
    "magnification": np.array([[1.0, 0.0], [0.0, 1.0]]),
    "anamorphosis0": np.array([[1.0, 0.0], [0.0, -1.0]]),
    "anamorphosis45": np.array([[0.0, 1.0], [1.0, 0.0]]),
}


def plate_scale_dms(cfg: SystemConfig) -> tuple[str, str]:
    """Names of the (lowest-, highest-) conjugated DMs used for the plate-scale modes."""
    dms = sorted(cfg.dms, key=lambda d: d.conjugation_m)
    if len(dms) < 2 or dms[-1].conjugation_m <= dms[0].conjugation_m:
        raise ValueError("plate-scale modes need two DMs at different conjugations")
    return dms[0].name, dms[-1].name


def quadratic_coefficient(h_low_m: float, h_high_m: float) -> float:
    """``a`` [m⁻¹] of the quadratic giving one unit (1 rad/rad) of plate-scale change."""
    return 1.0 / (2.0 * (h_high_m - h_low_m))


def _commands(plane: PlaneModel, a: float, names: tuple[str, ...]) -> np.ndarray:
    zn = [_ZERNIKE_OF[n][0] for n in names]
    z = low_order_commands(
        zn, plane.positions, plane.influence, plane.metapupil_m, plane.inner_diameter_m
    )
    r2 = (0.5 * plane.metapupil_m) ** 2
    return z * np.array([a * r2 * _ZERNIKE_OF[n][1] for n in names])


def plate_scale_commands(
    cfg: SystemConfig, names: tuple[str, ...] = PLATE_SCALE_MODES
) -> dict[str, np.ndarray]:
    """DM commands per DM name, ``(n_act, len(names))`` [m of OPD per unit of mode].

    Every configured DM gets an entry (zeros except the lowest and highest DMs). One unit
    of mode is a dimensionless plate-scale change of 1 (module docstring).
    """
    for n in names:
        if n not in _ZERNIKE_OF:
            raise ValueError(f"unknown plate-scale mode {n!r}; known: {PLATE_SCALE_MODES}")
    low, high = plate_scale_dms(cfg)
    planes = {d.name: dm_model(cfg, d.name) for d in cfg.dms}
    a = quadratic_coefficient(planes[low].distance_m, planes[high].distance_m)
    out = {name: np.zeros((p.n_actuators, len(names))) for name, p in planes.items()}
    out[high] = _commands(planes[high], a, names)
    out[low] = -_commands(planes[low], a, names)
    return out


def plate_scale_tilt(names: tuple[str, ...], theta: np.ndarray) -> np.ndarray:
    """Tilts ``(n_dir, 2, len(names))`` [rad per unit] of the modes at directions (n_dir, 2)."""
    theta = np.atleast_2d(np.asarray(theta, dtype=float))
    return np.stack([theta @ PLATE_SCALE_TILT[n].T for n in names], axis=-1)
