"""Zonal models and modal bases of the configuration's planes (DMs and reconstruction layers).

A plane is a DM (named by its config name) or a reconstruction layer (named ``L{i}``, as
in :func:`morfeo_calib.config.derived.summary`): a zonal grid (actuators or layer
elements) with influence functions over the plane's meta-pupil (technical field), at a
fixed distance along the line of sight.

Layers have no influence-function field in the configuration; their zonal elements use
the Gaussian of :class:`~morfeo_calib.config.models.InfluenceFunction`'s defaults
(coupling 0.3 at one layer pitch) unless another is passed.

Mode numbering follows :mod:`morfeo_calib.config.models` (Noll-like, 1 = piston):
``first_mode`` is the first controlled mode and ``n_modes`` how many follow.

* ``kl``: :func:`morfeo_calib.modes.kl.kl_basis` with the Noll Zernikes
  2 … ``first_mode − 1`` as fixed leading modes, so that the modes below ``first_mode``
  are exactly piston, tip, tilt, focus … and the returned KL modes are orthogonal to them;
* ``zernike``: least-squares fits of Noll ``first_mode`` … on the meta-pupil disc, the
  fitted piston removed (j ≥ 2: exactly zero mean) and normalised to 1 m RMS over the
  sampled meta-pupil;
* ``zonal``: the identity (one "mode" per actuator; ``first_mode``/``n_modes`` unused).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from morfeo_calib.config import derived
from morfeo_calib.config.models import InfluenceFunction, SystemConfig
from morfeo_calib.modes.influence import Influence, influence_matrix, make_influence
from morfeo_calib.modes.kl import kl_basis
from morfeo_calib.modes.low_order import default_spacing, fit_commands, plane_grid_samples
from morfeo_calib.modes.zernike import zernike_basis
from morfeo_calib.units import NM


@dataclass(frozen=True, eq=False)
class PlaneModel:
    """Zonal description of one plane (SI units; positions (n, 2) in the plane frame)."""

    name: str
    kind: Literal["dm", "layer"]
    distance_m: float
    positions: np.ndarray
    influence: Influence
    metapupil_m: float
    inner_diameter_m: float
    basis: Literal["kl", "zernike", "zonal"]
    first_mode: int
    n_modes: int

    @property
    def n_actuators(self) -> int:
        return len(self.positions)


def _geometry(cfg: SystemConfig, distance: float) -> tuple[float, float]:
    return (
        derived.plane_metapupil_m(cfg, distance),
        2.0 * derived.plane_inner_radius_m(cfg, distance),
    )


def dm_model(cfg: SystemConfig, name: str) -> PlaneModel:
    """The DM called ``name``: actuator grid (or the file's positions) and IFs."""
    dms = {d.name: d for d in cfg.dms}
    if name not in dms:
        raise KeyError(f"no DM named {name!r}; known: {sorted(dms)}")
    dm = dms[name]
    file_positions, influence = make_influence(dm.influence, dm.pitch_m)
    positions = derived.dm_actuator_positions(cfg, dm) if file_positions is None else file_positions
    d, inner = _geometry(cfg, dm.conjugation_m)
    return PlaneModel(
        dm.name,
        "dm",
        dm.conjugation_m,
        positions,
        influence,
        d,
        inner,
        dm.modal_basis,
        dm.first_mode,
        dm.n_modes,
    )


#: Influence functions of the layers' zonal elements (the config has no field for them).
LAYER_INFLUENCE = InfluenceFunction()


def layer_model(
    cfg: SystemConfig, index: int, influence: InfluenceFunction = LAYER_INFLUENCE
) -> PlaneModel:
    """Reconstruction layer ``index`` (named ``L{index}``): zonal grid and Gaussian IFs."""
    layer = cfg.reconstruction[index]
    _, inf = make_influence(influence, layer.pitch_m)
    d, inner = _geometry(cfg, layer.distance_m)
    return PlaneModel(
        f"L{index}",
        "layer",
        layer.distance_m,
        derived.layer_grid_positions(cfg, layer),
        inf,
        d,
        inner,
        "kl",
        layer.first_mode,
        layer.n_modes,
    )


def plane_models(cfg: SystemConfig) -> dict[str, PlaneModel]:
    """Every plane by name: DMs in config order, then layers ``L0`` …"""
    out = {dm.name: dm_model(cfg, dm.name) for dm in cfg.dms}
    out.update({f"L{i}": layer_model(cfg, i) for i in range(len(cfg.reconstruction))})
    return out


@dataclass(frozen=True, eq=False)
class ModalBasis:
    """``m2c[actuator, mode]`` [m per m RMS over the meta-pupil] of a plane's controlled modes.

    ``variances`` [m²] (KL only: zenith turbulence of the whole profile, scale per layer
    with its Cn² fraction), ``first_mode`` the Noll-like index of column 0.
    """

    plane: str
    m2c: np.ndarray
    first_mode: int
    variances: np.ndarray | None = None


def modal_basis(cfg: SystemConfig, plane: PlaneModel) -> ModalBasis:
    """Controlled modes of ``plane`` (module docstring); von Kármán r0/L0 from the config."""
    if plane.basis == "zonal":
        return ModalBasis(plane.name, np.eye(plane.n_actuators), 1)
    fm, n = plane.first_mode, plane.n_modes
    if plane.basis == "kl":
        if fm < 2:
            raise ValueError(f"{plane.name}: KL modes exclude piston, first_mode must be ≥ 2")
        n_fixed = fm - 2
        total = n_fixed + n
        lam = cfg.atmosphere.reference_wavelength_nm * NM
        kl = kl_basis(
            plane.positions,
            plane.influence,
            plane.metapupil_m,
            derived.r0_zenith_m(cfg),
            cfg.atmosphere.outer_scale_m,
            inner_diameter=plane.inner_diameter_m,
            n_modes=total,
            n_zernike=n_fixed,
            wavelength=lam,
        )
        return ModalBasis(plane.name, kl.m2c[:, n_fixed:], fm, kl.variances[n_fixed:])
    # Zernike fits
    h = default_spacing(plane.positions, plane.influence)
    pts, w, _, _ = plane_grid_samples(plane.metapupil_m, plane.inner_diameter_m, h)
    w = w / w.sum()
    z = zernike_basis(
        [1, *range(max(fm, 2), fm + n)], pts[:, 0], pts[:, 1], 0.5 * plane.metapupil_m
    )
    f = influence_matrix(plane.positions, plane.influence, pts)
    fit = fit_commands(f, z, w)
    surf = np.asarray(f @ fit)
    # remove the fitted piston from every other mode: zero mean over the meta-pupil
    mean = w @ surf
    m2c = fit[:, 1:] - np.outer(fit[:, 0], mean[1:] / mean[0])
    if fm == 1:
        m2c = np.column_stack([fit[:, 0], m2c])
    m2c /= np.sqrt(w @ np.asarray(f @ m2c) ** 2)
    return ModalBasis(plane.name, m2c, fm)
