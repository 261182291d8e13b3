"""A measured interaction matrix of probe modes: what SPRINT estimates from.

A :class:`MeasuredInteraction` is the response of one WFS to a set of probe modes of one
DM: ``matrix[slope, probe]`` in rad of slope per m RMS of mode (the units of the
``interaction`` product's modal blocks), slopes in the product's order (x then y over the
WFS's valid subapertures in row-major order, lenslet frame). ``probe_modes`` are the
Noll-like 1-based indices of the probes in the DM's controlled modal basis (the
``modal_basis`` product; column ``j − first_mode`` of its M2C). ``noise_rms`` is the
per-element standard deviation of the measurement noise [rad/m] when known (e.g. from the
push-pull repeatability), else ``None``: one number for every element, or one per probe
column (n_probes,) when the noise differs between probes (:meth:`MeasuredInteraction.
noise_per_probe`). ``sign_from_model``: the columns' signs are
not measured (demodulated closed-loop telemetry: the loop's phase at a probe frequency
may exceed 90°), so the estimator takes each column's sign from the synthetic model at
the working point; a push-pull measurement keeps its signs and a column of the opposite
sign is refused.

:func:`check_measurement` refuses what cannot be an interaction matrix — wrong shape,
non-finite entries, all zeros — with a :class:`~morfeo_calib.errors.MorfeoError` naming
the pair and the problem; the signal test against a model (pure noise) is the
estimator's, which has the model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from morfeo_calib.errors import MorfeoError


class BadMeasurement(MorfeoError):
    """A measured interaction matrix that cannot be used (shape, NaN, zeros, no signal)."""


@dataclass(frozen=True, eq=False)
class MeasuredInteraction:
    """One (WFS, DM) measured interaction of probe modes (module docstring for units)."""

    wfs: str
    dm: str
    probe_modes: tuple[int, ...]
    matrix: np.ndarray
    zenith_angle_deg: float
    noise_rms: float | np.ndarray | None = None
    source: str = ""
    sign_from_model: bool = False

    @property
    def pair(self) -> tuple[str, str]:
        return (self.wfs, self.dm)

    def noise_per_probe(self) -> np.ndarray | None:
        """The noise standard deviation of each probe column [rad/m] (n_probes,), or
        ``None`` when not stated; a scalar ``noise_rms`` applies to every column."""
        if self.noise_rms is None:
            return None
        a = np.asarray(self.noise_rms, dtype=float)
        if a.ndim == 0:
            return np.full(len(self.probe_modes), float(a))
        return a.reshape(-1)


def check_measurement(m: MeasuredInteraction, n_slopes: int) -> None:
    """Raise :class:`BadMeasurement` unless ``m`` is a finite, non-zero (n_slopes, n_probes)
    matrix with one column per distinct probe mode."""
    where = f"measured interaction {m.wfs}/{m.dm}"
    a = np.asarray(m.matrix)
    if a.ndim != 2:
        raise BadMeasurement(f"{where}: expected a 2-D matrix, got shape {a.shape}")
    n_probes = len(m.probe_modes)
    if len(set(m.probe_modes)) != n_probes:
        raise BadMeasurement(f"{where}: repeated probe modes {list(m.probe_modes)}")
    if a.shape != (n_slopes, n_probes):
        raise BadMeasurement(
            f"{where}: shape {a.shape}, expected ({n_slopes} slopes, {n_probes} probe modes)"
        )
    if not np.issubdtype(a.dtype, np.number):
        raise BadMeasurement(f"{where}: non-numeric dtype {a.dtype}")
    bad = ~np.isfinite(a)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise BadMeasurement(
            f"{where}: {int(bad.sum())} non-finite entries (first at slope {r}, probe {c})"
        )
    zero = ~np.any(a != 0, axis=0)
    if zero.all():
        raise BadMeasurement(f"{where}: the matrix is all zeros")
    if zero.any():
        raise BadMeasurement(
            f"{where}: probe column(s) {np.flatnonzero(zero).tolist()} are all zeros"
        )
    if m.noise_rms is not None:
        noise = np.asarray(m.noise_rms, dtype=float)
        if noise.ndim > 1 or (noise.ndim == 1 and noise.size != n_probes):
            raise BadMeasurement(
                f"{where}: noise_rms must be one number or one per probe ({n_probes}), "
                f"got shape {noise.shape}"
            )
        if not (np.all(np.isfinite(noise)) and np.all(noise >= 0)):
            raise BadMeasurement(f"{where}: noise_rms must be finite and ≥ 0, got {m.noise_rms}")
