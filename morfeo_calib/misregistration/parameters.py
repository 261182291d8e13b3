"""Mis-registration parameters by their configuration names, and the estimate records.

The configuration (``misregistration.parameters``) names the parameters ``shift_x``,
``shift_y``, ``rotation``, ``magnification``, ``anamorphosis_0``, ``anamorphosis_45``;
internally they are the SI fields of
:class:`~morfeo_calib.optics.misregistration.Misregistration` (``shift_x_m`` [m],
``rotation_rad`` [rad], the others dimensionless). :func:`vector` / :func:`with_vector`
convert between a Misregistration and the vector of the chosen parameters (SI units, in
the order given).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from morfeo_calib.optics.misregistration import Misregistration

#: Configuration name → Misregistration field (SI units).
FIELD = {
    "shift_x": "shift_x_m",
    "shift_y": "shift_y_m",
    "rotation": "rotation_rad",
    "magnification": "magnification",
    "anamorphosis_0": "anamorphosis_0",
    "anamorphosis_45": "anamorphosis_45",
}

#: Unit of each parameter in SI (as stored in products).
SI_UNIT = {
    "shift_x": "m",
    "shift_y": "m",
    "rotation": "rad",
    "magnification": "1",
    "anamorphosis_0": "1",
    "anamorphosis_45": "1",
}


def check_names(names: Sequence[str]) -> tuple[str, ...]:
    bad = [n for n in names if n not in FIELD]
    if bad:
        raise ValueError(f"unknown mis-registration parameter(s) {bad}; known: {list(FIELD)}")
    return tuple(names)


def vector(m: Misregistration, names: Sequence[str]) -> np.ndarray:
    """The values of ``names`` in ``m`` (SI)."""
    return np.array([getattr(m, FIELD[n]) for n in check_names(names)], dtype=float)


def with_vector(
    m: Misregistration, names: Sequence[str], values: Sequence[float] | np.ndarray
) -> Misregistration:
    """``m`` with the parameters ``names`` set to ``values`` (SI)."""
    check_names(names)
    if len(values) != len(names):
        raise ValueError(f"{len(values)} values for {len(names)} parameters")
    return m.with_(**{FIELD[n]: float(v) for n, v in zip(names, values, strict=True)})


def human(name: str, value_si: float, pitch_m: float | None = None) -> str:
    """A parameter value in the units an AO engineer reads (pitch, degrees, percent)."""
    if name.startswith("shift"):
        s = f"{value_si:.4g} m"
        return s + (f" ({value_si / pitch_m:.4g} pitch)" if pitch_m else "")
    if name == "rotation":
        return f"{math.degrees(value_si):.4g}°"
    return f"{100.0 * value_si:.4g} %"


@dataclass(frozen=True, eq=False)
class PairEstimate:
    """SPRINT's estimate for one (WFS, DM) pair.

    ``misregistration`` is the estimate (SI; the parameters not estimated keep their
    initial values); ``covariance`` (n_par × n_par, SI, over ``parameters``) is the
    uncertainty propagated from the measurement noise. ``valid`` is False — with the
    ``reason`` — for a divergence, a step outside the capture range, or no convergence
    within the iteration budget. ``history`` holds one record per iteration:
    ``{"parameters": {name: SI value}, "step": {name: SI value}, "residual": relative fit
    residual, "recentred": bool}``. ``chi2_per_dof``: the final fit residual over the
    measurement's stated noise (``noise_rms``) with the model-error floor, per degree of
    freedom — ≈ 1 when the model explains the measurement, ≫ 1 for a parameter left out
    or a wrong label; ``None`` without ``noise_rms``; the estimate is invalid beyond
    ``chi2_limit``. ``probe_snr``: each probe's signal over its noise; ``outliers``: how
    many elements lie beyond ``max_outlier_sigma`` (``max_abs_z``: the largest |z|).
    ``chi2_noise_per_dof``: the same residual over the stated noise alone (no floor),
    invalid below ``chi2_lower`` (an overstated noise); ``None`` without a positive noise
    statement. ``unverified``: why the estimate cannot be checked (no noise statement),
    ``None`` when it can — an unverified estimate is not applied automatically.
    """

    wfs: str
    dm: str
    parameters: tuple[str, ...]
    misregistration: Misregistration
    covariance: np.ndarray
    valid: bool
    reason: str
    converged: bool
    iterations: int
    recentrings: int
    optical_gains: np.ndarray
    history: tuple[dict, ...]
    signal_correlation: float
    residual_rms: float
    chi2_per_dof: float | None = None
    chi2_limit: float | None = None
    probe_snr: np.ndarray | None = None
    outliers: int = 0
    max_abs_z: float = math.nan
    chi2_noise_per_dof: float | None = None
    chi2_lower: float | None = None
    unverified: str | None = None

    @property
    def values(self) -> np.ndarray:
        return vector(self.misregistration, self.parameters)

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))
