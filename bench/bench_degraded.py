"""Degraded command matrices: direct MMSE solve against the Woodbury update, same run.

A synthetic split-tomography problem with the MORFEO shape at reduced size — six LGS WFS
of ``S`` subapertures each, ``N`` layer modes, ``Q`` DM modes, elongation-like 2×2 noise
blocks, a von Kármán-like diagonal prior, a projection-like left factor ``L`` (Q × N) —
measured both ways in this process. The sizes keep the proportions of
``data/configs/morfeo.yaml`` (LGS slopes : layer modes : DM modes = 38 640 : 34 100 : 6 265)
at :data:`LAYER_MODES` layer modes, so that both routes' flop counts scale as at full size
(their ratio is scale-free; only the BLAS efficiency of the smaller blocks is not):

* **direct**: the MMSE solve over the valid LGS only (normal matrix, Cholesky, solve;
  :func:`~morfeo_calib.tomography.mmse.mmse_reconstructor`), then ``L R_K`` — what the
  pipeline did before the update; and the cheapest direct route, ``L N_K⁻¹`` first
  (:func:`~morfeo_calib.tomography.mmse.projected_reconstructor`);
* **update**: the whitened slope-space blocks ``B̂`` once per node, then per pattern
  the Cholesky of ``I − B̂_MM`` and ``Q_K + (Q̂_M Ŝ⁻¹ B̂_MK) W_K``
  (:func:`~morfeo_calib.tomography.degraded.degraded_command`).

Figures (``bench/results/degraded.json``, float64): the one-pattern speedups for one and
for two LGS missing, the node figure (nominal + 21 patterns, direct vs nominal + B̂ +
21 updates) and the largest relative difference between the two ``L R_K``.
"""

from __future__ import annotations

import itertools
import time
from pathlib import Path

import numpy as np

from bench.common import write_result
from morfeo_calib.sensors.noise import SlopeNoise, StackedNoise
from morfeo_calib.tomography.degraded import degraded_command, slope_index, slope_space_blocks
from morfeo_calib.tomography.mmse import mmse_reconstructor, projected_reconstructor

N_WFS = 6
#: Layer modes of the reduced problem (MORFEO: 34 100).
LAYER_MODES = 6000


def morfeo_proportions(layer_modes: int = LAYER_MODES) -> tuple[int, int, int]:
    """(subapertures per LGS WFS, layer modes, DM modes) in the proportions of the full
    MORFEO configuration, scaled to ``layer_modes``."""
    from morfeo_calib.config import derived, load_config

    cfg = load_config(Path(__file__).resolve().parents[1] / "data" / "configs" / "morfeo.yaml")
    slopes = [derived.n_slopes(cfg, w) for w in cfg.wfs if w.kind == "lgs"]
    n_full = sum(ly.n_modes for ly in cfg.reconstruction)
    q_full = sum(d.n_modes for d in cfg.dms)
    k = layer_modes / n_full
    return round(k * max(slopes) / 2), layer_modes, round(k * q_full)


S, N, Q = morfeo_proportions()


def problem(s: int = S, n: int = N, q: int = Q, seed: int = 0, dtype=np.float64):
    """(D̃, noise parts, Cφ⁻¹ diagonal, L) of a synthetic six-WFS problem."""
    rng = np.random.default_rng(seed)
    m = 2 * s * N_WFS
    d = (rng.standard_normal((m, n)) / np.sqrt(n)).astype(dtype)
    parts = []
    for _ in range(N_WFS):
        xx, yy = rng.uniform(0.5, 2.0, s), rng.uniform(0.5, 2.0, s)
        xy = rng.uniform(-0.4, 0.4, s) * np.sqrt(xx * yy)
        parts.append(SlopeNoise(1e-2 * xx, 1e-2 * yy, 1e-2 * xy))
    prior_inv = np.arange(1, n + 1) ** (11 / 6)
    left = (rng.standard_normal((q, n)) / np.sqrt(n)).astype(dtype)
    return d, parts, prior_inv, left


def rows_of(d: np.ndarray, sizes):
    off = np.cumsum([0, *sizes])
    return lambda w: np.array(d[off[w] : off[w + 1]])


def direct(d, parts, prior_inv, left, present, projected: bool = False):
    """``L R_K`` by a direct solve over the valid WFS, and its time [s]."""
    sizes = [p.n_slopes for p in parts]
    kept, _ = slope_index(sizes, present)
    keep = StackedNoise([p for p, ok in zip(parts, present, strict=True) if ok])
    t0 = time.perf_counter()
    if projected:
        lr_k, _ = projected_reconstructor(d[kept], keep, prior_inv, left, dtype=d.dtype)
    else:
        r_k, _ = mmse_reconstructor(d[kept], keep, prior_inv, dtype=d.dtype)
        lr_k = left @ r_k
    return lr_k, time.perf_counter() - t0


def nominal(d, parts, prior_inv, left):
    """``R``, ``Q = L R``, the ``B̂`` blocks and the times of both steps [s]."""
    sizes = [p.n_slopes for p in parts]
    t0 = time.perf_counter()
    r, _ = mmse_reconstructor(d, StackedNoise(parts), prior_inv, dtype=d.dtype)
    q = left @ r
    t_nominal = time.perf_counter() - t0
    t0 = time.perf_counter()
    blocks, _ = slope_space_blocks(rows_of(d, sizes), r, parts)
    return r, q, blocks, t_nominal, time.perf_counter() - t0


def one_pattern(d, parts, prior_inv, left, q, blocks, n_missing: int) -> dict:
    """Direct (both routes) against the update for the first ``n_missing`` WFS lost."""
    present = [i >= n_missing for i in range(N_WFS)]
    want, t_direct = direct(d, parts, prior_inv, left, present)
    _, t_projected = direct(d, parts, prior_inv, left, present, projected=True)
    t0 = time.perf_counter()
    got = degraded_command(q, blocks, parts, present).q
    t_update = time.perf_counter() - t0
    return {
        "direct_s": t_direct,
        "direct_projected_s": t_projected,
        "update_s": t_update,
        "speedup": t_direct / t_update,
        "speedup_vs_projected_direct": t_projected / t_update,
        "relative_difference": float(np.linalg.norm(got - want) / np.linalg.norm(want)),
    }


def main() -> dict:
    d, parts, prior_inv, left = problem()
    r, q, blocks, t_nominal, t_b = nominal(d, parts, prior_inv, left)
    figures: dict = {
        "size": {"slopes": d.shape[0], "layer_modes": N, "dm_modes": Q, "dtype": "float64"}
    }
    pats = {f"{k}_missing": one_pattern(d, parts, prior_inv, left, q, blocks, k) for k in (1, 2)}
    t0 = time.perf_counter()
    for k in (1, 2):
        for miss in itertools.combinations(range(N_WFS), k):
            degraded_command(q, blocks, parts, [i not in miss for i in range(N_WFS)])
    t_all_updates = time.perf_counter() - t0
    t_all_direct = 6 * pats["1_missing"]["direct_s"] + 15 * pats["2_missing"]["direct_s"]
    figures.update(
        {
            "nominal_s": t_nominal,
            "slope_space_matrix_s": t_b,
            "one_pattern": pats,
            "degraded_speedup": pats["1_missing"]["speedup"],
            "degraded_speedup_two_missing": pats["2_missing"]["speedup"],
            "node": {
                "patterns": 21,
                "direct_s (nominal + 21 solves)": t_nominal + t_all_direct,
                "update_s (nominal + B + 21 updates)": t_nominal + t_b + t_all_updates,
                "ratio": (t_nominal + t_all_direct) / (t_nominal + t_b + t_all_updates),
            },
            "max_relative_difference": max(p["relative_difference"] for p in pats.values()),
        }
    )
    write_result("degraded", figures)
    return figures


if __name__ == "__main__":
    print(main())
