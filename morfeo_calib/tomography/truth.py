"""Ref (truth) reconstructor: slow layer modes from the three Ref WFS, per validity pattern.

Modes: on each reconstruction layer ``L{i}`` the first ``min(n_modes_per_layer,
layer.n_modes)`` modes of :func:`morfeo_calib.modes.planes.modal_basis` (KL, starting at
the layer's ``first_mode``: Noll 5, astigmatism, on the ground layer and Noll 7, third
radial order, above, as in the HO convention), in m RMS over the layer's meta-pupil.
Layer-mode vector: layers in order, modes in order within a layer.

Interaction matrix: ``D[slope, mode]`` from
:func:`morfeo_calib.interaction.blocks.interaction_block` for every (Ref WFS, layer) pair
(rad per m RMS; per WFS x then y slopes over the valid subapertures, row-major, lenslet
axes; WFS in config order).

Reconstructor: weighted least squares on the modes a pattern of sensors observes, through
:func:`morfeo_calib.multirate.lut.reduced_reconstructor`. Three 4×4 (mini) or 8×8 sensors
give at most as many independent modes as slopes, and a single NGS sees only one line of
sight through all layers, so the rank limits the estimate. Modes are tried by increasing
rank within a layer, interleaved across layers (ground first at each rank), and one is kept
only when at least ``rtol`` (default 0.3) of its weighted signal norm is new with respect
to the modes already kept; this keeps the reduced system well conditioned (unweighted
condition number below 10³ for every pattern on mini, against 2×10³–3×10⁴ when every
rank-allowed mode is kept). A degenerate cluster of a layer's KL modes (equal variances,
:func:`morfeo_calib.modes.canonical.clusters` with the KL basis's tolerances; the pairs of
odd azimuthal order on a square grid) is kept or dropped whole (:func:`ref_groups`), so
the selection does not depend on the rotation of the basis inside the pair. Rows of
modes not kept are exactly zero. Weights: inverse Ref slope noise variances
(:func:`morfeo_calib.sensors.noise.wfs_slope_noise`) or ones.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import cast

import numpy as np

from morfeo_calib.config.models import SystemConfig, WavefrontSensor
from morfeo_calib.interaction.blocks import interaction_block, wfs_geometry
from morfeo_calib.modes.canonical import CLUSTER_RTOL, clusters
from morfeo_calib.modes.kl import KL_CLUSTER_ATOL
from morfeo_calib.modes.planes import modal_basis, plane_models
from morfeo_calib.multirate.lut import ReconstructorLUT, build_lut, reduced_reconstructor
from morfeo_calib.sensors.noise import wfs_slope_noise

REF_RTOL = 0.3
N_MODES_PER_LAYER = 50


def ref_sensors(cfg: SystemConfig) -> list[WavefrontSensor]:
    """The Ref WFS of the configuration, in config order."""
    return [w for w in cfg.wfs if w.kind == "ref"]


def ref_mode_counts(cfg: SystemConfig, n_modes_per_layer: int = N_MODES_PER_LAYER) -> list[int]:
    """Number of Ref modes on each reconstruction layer."""
    return [min(n_modes_per_layer, layer.n_modes) for layer in cfg.reconstruction]


def ref_priority(counts: list[int]) -> list[int]:
    """Mode indices by rank within the layer, then layer (ground first)."""
    offsets = np.concatenate([[0], np.cumsum(counts)[:-1]])
    keys = [(k, i) for i, n in enumerate(counts) for k in range(n)]
    return [int(offsets[i] + k) for k, i in sorted(keys)]


def _layer_bases(cfg, counts, layer_m2c, layer_variances):
    """(M2C, KL variances) of each layer: the given ones, else computed."""
    if layer_m2c is None:
        planes = plane_models(cfg)
        bases = [modal_basis(cfg, planes[f"L{i}"]) for i in range(len(counts))]
        return [b.m2c for b in bases], [b.variances for b in bases]
    return list(layer_m2c), None if layer_variances is None else list(layer_variances)


def ref_interaction(
    cfg: SystemConfig,
    zenith_angle_deg: float | None = None,
    n_modes_per_layer: int = N_MODES_PER_LAYER,
    layer_m2c: Sequence[np.ndarray] | None = None,
) -> tuple[np.ndarray, list[slice], list[int]]:
    """``(D[slope, layer mode], row slice per Ref WFS, modes per layer)``.

    ``layer_m2c`` (one M2C per layer, e.g. from the ``modal_basis`` product) avoids
    recomputing the layers' KL bases.
    """
    sensors = ref_sensors(cfg)
    if not sensors:
        raise ValueError("the configuration has no Ref WFS")
    planes = plane_models(cfg)
    counts = ref_mode_counts(cfg, n_modes_per_layer)
    layer_m2c, _ = _layer_bases(cfg, counts, layer_m2c, None)
    m2c = [np.asarray(layer_m2c[i])[:, :n] for i, n in enumerate(counts)]
    rows = []
    for w in sensors:
        g = wfs_geometry(cfg, w.name, zenith_angle_deg)
        blocks = [  # modal: m2c is given
            cast(np.ndarray, interaction_block(cfg, g, planes[f"L{i}"], m2c=m).modal)
            for i, m in enumerate(m2c)
        ]
        rows.append(np.hstack(blocks).astype(float))
    edges = np.cumsum([0] + [len(r) for r in rows])
    slices = [slice(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True)]
    return np.vstack(rows), slices, counts


def ref_groups(counts: Sequence[int], variances: Sequence[np.ndarray]) -> list[tuple[int, ...]]:
    """Degenerate clusters (two modes or more) of the Ref modes in the stacked layer-mode
    vector: per layer, the clusters of its first ``counts[i]`` KL ``variances`` with the
    tolerances of the KL basis's canonical form (:mod:`morfeo_calib.modes.kl`). A cluster
    cut by the count keeps its members below it."""
    out = []
    start = 0
    for n, var in zip(counts, variances, strict=True):
        if var is None:
            raise ValueError("the Ref modes need the layers' KL variances (degenerate clusters)")
        v = np.asarray(var, dtype=float)[:n]
        for sl in clusters(v, CLUSTER_RTOL, KL_CLUSTER_ATOL):
            if sl.stop - sl.start > 1:
                out.append(tuple(range(start + sl.start, start + sl.stop)))
        start += n
    return out


def ref_weights(cfg: SystemConfig, noise: bool = True) -> np.ndarray:
    """Slope weights: inverse noise variances [rad⁻²] (``noise``) or ones."""
    parts: list[np.ndarray] = []
    for w in ref_sensors(cfg):
        sn = wfs_slope_noise(cfg, w)
        parts += [1.0 / sn.xx, 1.0 / sn.yy] if noise else [np.ones(2 * sn.n_subap)]
    return np.concatenate(parts)


def ref_reconstructor(
    cfg: SystemConfig,
    validity: tuple[bool, ...] | None = None,
    noise: bool = True,
    rtol: float = REF_RTOL,
    n_modes_per_layer: int = N_MODES_PER_LAYER,
    layer_m2c: Sequence[np.ndarray] | None = None,
    layer_variances: Sequence[np.ndarray] | None = None,
) -> tuple[np.ndarray, tuple[int, ...]]:
    """``(R[layer mode, slope], kept modes)`` for the Ref sensors valid in ``validity``.

    ``layer_m2c`` and ``layer_variances`` (the layers' KL bases, e.g. from the
    ``modal_bases`` product) go together; without them the bases are computed."""
    counts = ref_mode_counts(cfg, n_modes_per_layer)
    m2c, var = _layer_bases(cfg, counts, layer_m2c, layer_variances)
    if var is None:
        raise ValueError("layer_m2c needs layer_variances (the KL variances of each layer)")
    d, slices, counts = ref_interaction(cfg, n_modes_per_layer=n_modes_per_layer, layer_m2c=m2c)
    v = (True,) * len(slices) if validity is None else tuple(validity)
    w = ref_weights(cfg, noise)
    groups = ref_groups(counts, var)
    return reduced_reconstructor(d, slices, v, w, ref_priority(counts), rtol, groups)


def ref_lut(
    cfg: SystemConfig,
    noise: bool = True,
    rtol: float = REF_RTOL,
    n_modes_per_layer: int = N_MODES_PER_LAYER,
) -> ReconstructorLUT:
    """LUT over the ``2^N − 1`` Ref validity patterns, with the 10× multi-rate rule."""
    counts = ref_mode_counts(cfg, n_modes_per_layer)
    m2c, var = _layer_bases(cfg, counts, None, None)
    d, slices, counts = ref_interaction(cfg, n_modes_per_layer=n_modes_per_layer, layer_m2c=m2c)
    rates = [w.frame_rate_hz for w in ref_sensors(cfg)]
    return build_lut(
        d,
        slices,
        ref_weights(cfg, noise),
        ref_priority(counts),
        rtol,
        rates_hz=rates,
        groups=ref_groups(counts, var),
    )
