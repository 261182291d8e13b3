"""Interaction-matrix calibration on the runner's independent model: push-pull of DM modes.

What a telescope-side calibration does, on the simulated telescope: with the
atmosphere off, each probe shape ``c_j`` (actuator strokes [m], e.g. a column of a DM's
M2C: one metre RMS of mode ``j``) is applied with amplitude ``+a`` then ``−a`` and the
WFS frames are read (:meth:`~morfeo_calib.runner.physical_model.PhysicalModel.read`:
photon/read/elongation noise at each WFS's own integration time, inhibition and sodium
focus as set); the column is ``(s₊ − s₋) / 2a`` [rad per m RMS], averaged over
``repeats`` push-pull pairs. Static terms (sodium focus bias) cancel in the difference.

The noise figure returned is the per-element RMS of the measured matrix predicted from
noise-only frames read the same way: ``σ / (a √(2 · repeats))`` with ``σ`` the RMS of the
frame noise over the WFS's slopes.

The DMs are the runner's own (:mod:`morfeo_calib.runner.propagation`), with the true
placement the :class:`PhysicalModel` was built with: this is how a measured matrix with a
known *true* mis-registration (:func:`~morfeo_calib.runner.gate.true_dm_misregistration`)
is obtained for SPRINT, independently of the closed-form
interaction model it will be compared with.
"""

from __future__ import annotations

import math

import numpy as np

from morfeo_calib.runner.physical_model import PhysicalModel


def push_pull(
    pm: PhysicalModel,
    wfs: str,
    dm: str,
    shapes: np.ndarray,
    *,
    amplitude_m: float = 50e-9,
    repeats: int = 1,
    noise: bool | None = None,
) -> tuple[np.ndarray, float]:
    """Measured ``D[slope, probe]`` [rad/m] of ``wfs`` for the ``shapes`` (actuator, probe)
    of ``dm``, and the predicted per-element noise RMS [rad/m] (0 without noise).

    ``noise`` defaults to the model's own ``options.noise``.
    """
    if not (amplitude_m > 0 and math.isfinite(amplitude_m)):
        raise ValueError(f"push-pull amplitude must be > 0, got {amplitude_m}")
    if repeats < 1:
        raise ValueError(f"repeats must be ≥ 1, got {repeats}")
    shapes = np.asarray(shapes, dtype=float)
    cols = pm.command_slices[dm]
    if shapes.ndim != 2 or shapes.shape[0] != cols.stop - cols.start:
        raise ValueError(
            f"{dm} has {cols.stop - cols.start} actuators; shapes have shape {shapes.shape}"
        )
    rows = pm.slope_slices[wfs]
    noisy = pm.options.noise if noise is None else bool(noise)
    sensor = pm.wfs_by_name(wfs)
    rng = pm._noise_rng if noisy else None
    response = pm.dm_to_slopes[rows][:, cols] @ shapes  # noise-free slopes per m of probe
    out = np.zeros_like(response)
    for _ in range(repeats):
        for j in range(shapes.shape[1]):
            plus = sensor.read(amplitude_m * response[:, j], rng, noise=noisy)
            minus = sensor.read(-amplitude_m * response[:, j], rng, noise=noisy)
            out[:, j] += (plus - minus) / (2.0 * amplitude_m)
    out /= repeats
    sigma = 0.0
    if noisy:
        frames = np.stack([sensor.read(np.zeros(response.shape[0]), rng) for _ in range(16)])
        sigma = float(np.sqrt(np.mean(np.var(frames, axis=0, ddof=1))))  # static terms out
    return out, sigma / (amplitude_m * math.sqrt(2.0 * repeats))
