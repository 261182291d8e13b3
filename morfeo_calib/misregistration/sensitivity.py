"""SPRINT's meta-sensitivity: how the probe modes' interaction matrix moves with each
mis-registration parameter, around a working point.

For one (WFS, DM) pair and probe modes ``P`` (the probe columns of the DM's M2C,
:func:`~morfeo_calib.misregistration.probes.probe_m2c`), the model matrix at a
mis-registration ``p`` is ``d(p) = D_zonal(p) @ P`` [rad of slope per m RMS of mode],
``(n_slopes, n_probes)``, from the closed-form
:func:`~morfeo_calib.interaction.blocks.interaction_block`. The meta-sensitivity at the
working point ``p0`` stacks, for each estimated parameter ``k``, the vectorised derivative

    ``Σ[:, k] = vec(∂d/∂p_k)(p0)``,  ``vec(M) = M.ravel(order="F")`` (probe after probe),

by central differences of the closed form (steps
:func:`~morfeo_calib.interaction.blocks.default_steps`: 1e-3 pitch of displacement),
in rad/m per unit of the parameter (per m for shifts, per rad for rotation, per 1 for the
dimensionless ones). :meth:`MetaSensitivity.gain_free` removes from each probe's block its
component along that probe's model column: the part a per-probe optical gain absorbs
(SPRINT normalises the measured matrix probe by probe), leaving what the gain-normalised
measurement can see.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from morfeo_calib.config.models import SystemConfig
from morfeo_calib.interaction.blocks import WFSGeometry, default_steps, interaction_block
from morfeo_calib.misregistration.parameters import FIELD, check_names
from morfeo_calib.modes.planes import PlaneModel
from morfeo_calib.optics.misregistration import Misregistration


def vec(matrix: np.ndarray) -> np.ndarray:
    """Column-stacked ``(n_slopes·n_probes,)`` vector of a ``(n_slopes, n_probes)`` matrix."""
    return np.asarray(matrix).ravel(order="F")


def model_matrix(
    cfg: SystemConfig,
    wfs_geom: WFSGeometry,
    plane: PlaneModel,
    probe_m2c: np.ndarray,
    misregistration: Misregistration | None = None,
) -> np.ndarray:
    """Closed-form interaction matrix of the probes, ``D_zonal(p) @ probe_m2c``
    ``(n_slopes, n_probes)`` [rad per m RMS of mode], at ``misregistration`` (SI)."""
    mis = None if misregistration is None or misregistration.is_identity else misregistration
    zonal = interaction_block(cfg, wfs_geom, plane, misregistration=mis).zonal
    return np.asarray(zonal @ np.asarray(probe_m2c, dtype=float), dtype=float)


@dataclass(frozen=True, eq=False)
class MetaSensitivity:
    """Meta-sensitivity of one (WFS, DM) pair at a working point (module docstring).

    ``model``: ``d(p0)`` (n_slopes, n_probes) [rad/m RMS]; ``sensitivity``: ``Σ``
    (n_slopes·n_probes, n_params) [rad/m RMS per SI unit of each parameter], columns in
    the order of ``parameters`` (configuration names, e.g. ``"shift_x"``); ``steps``: the
    central-difference step of each parameter (SI).
    """

    wfs: str
    dm: str
    working_point: Misregistration
    parameters: tuple[str, ...]
    model: np.ndarray
    sensitivity: np.ndarray
    steps: dict[str, float]

    @property
    def n_slopes(self) -> int:
        return self.model.shape[0]

    @property
    def n_probes(self) -> int:
        return self.model.shape[1]

    def gain_free(self, model: np.ndarray | None = None) -> np.ndarray:
        """``Σ`` with each probe block projected orthogonally to its model column
        (``model``, default the working point's): the sensitivity left after a per-probe
        optical-gain normalisation (module docstring). Same shape and units as ``Σ``."""
        d = self.model if model is None else np.asarray(model, dtype=float)
        ns, npb = d.shape
        s = self.sensitivity.reshape(npb, ns, -1).copy()  # [probe, slope, param]
        for j in range(npb):
            dj = d[:, j]
            nn = float(dj @ dj)
            if nn > 0:
                s[j] -= np.outer(dj, dj @ s[j]) / nn
        return s.reshape(npb * ns, -1)

    def predict(self, delta: Sequence[float]) -> np.ndarray:
        """Linear prediction ``d(p0) + ∂d/∂p · δ`` (n_slopes, n_probes) for a parameter step
        ``delta`` (SI, order of ``parameters``)."""
        lin = self.sensitivity @ np.asarray(delta, dtype=float)
        return self.model + lin.reshape(self.n_probes, self.n_slopes).T


def meta_sensitivity(
    cfg: SystemConfig,
    wfs_geom: WFSGeometry,
    plane: PlaneModel,
    probe_m2c: np.ndarray,
    working_point: Misregistration | None = None,
    parameters: Sequence[str] | None = None,
    steps: dict[str, float] | None = None,
) -> MetaSensitivity:
    """Model and meta-sensitivity of the probes at ``working_point`` (module docstring).

    ``parameters``: configuration names (default ``cfg.misregistration.parameters``);
    ``steps``: central-difference steps by Misregistration field name (SI; default
    :func:`~morfeo_calib.interaction.blocks.default_steps`).
    """
    if plane.kind != "dm":
        raise ValueError(f"{plane.name} is a {plane.kind}: only DMs have a mis-registration")
    wp = Misregistration() if working_point is None else working_point
    names = check_names(cfg.misregistration.parameters if parameters is None else parameters)
    if not names:
        raise ValueError("no mis-registration parameter to estimate")
    st = default_steps(plane) if steps is None else {**default_steps(plane), **steps}
    p2c = np.asarray(probe_m2c, dtype=float)
    model = model_matrix(cfg, wfs_geom, plane, p2c, wp)
    cols = []
    used = {}
    for name in names:
        field = FIELD[name]
        delta = float(st[field])
        if not (delta > 0 and np.isfinite(delta)):
            raise ValueError(f"step for {name} must be positive and finite, got {delta}")
        v = getattr(wp, field)
        plus = model_matrix(cfg, wfs_geom, plane, p2c, wp.with_(**{field: v + delta}))
        minus = model_matrix(cfg, wfs_geom, plane, p2c, wp.with_(**{field: v - delta}))
        cols.append(vec((plus - minus) / (2.0 * delta)))
        used[name] = delta
    return MetaSensitivity(wfs_geom.name, plane.name, wp, names, model, np.column_stack(cols), used)
