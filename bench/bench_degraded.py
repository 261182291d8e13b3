"""Degraded reconstructors: direct MMSE solve against the Woodbury update, same run.

A synthetic split-tomography problem with the MORFEO shape at reduced size — six LGS WFS
of ``S`` subapertures each, ``N`` layer modes, ``Q`` DM modes, elongation-like 2×2 noise
blocks, a von Kármán-like diagonal prior — measured both ways in this process:

* **direct**: the MMSE solve over the valid LGS only (normal matrix, Cholesky, solve;
  :func:`~morfeo_calib.tomography.mmse.mmse_reconstructor`), then ``L R_K`` with a
  projection-like left factor ``L`` (Q × N);
* **update**: ``B = D̃ R`` once per node, then per pattern the small LU/solve for ``T``
  and ``(L R)_K = (L R)[:, K] + (L R)[:, M] T``
  (:mod:`~morfeo_calib.tomography.degraded`).

Figures (``bench/results/degraded.json``): the one-pattern speedup for one and for two LGS
missing, the node figure (nominal + 21 patterns, direct vs nominal + B + 21 updates), the
largest relative difference between the two ``L R_K``, and the FLOP model of both paths at
the full MORFEO size (``docs`` figures: 6 × 6464 slopes, 34 100 layer modes, 6265 DM
modes) from :func:`~morfeo_calib.tomography.degraded.update_flops`.
"""

from __future__ import annotations

import itertools
import time

import numpy as np

from bench.common import write_result
from morfeo_calib.sensors.noise import SlopeNoise, StackedNoise
from morfeo_calib.tomography.degraded import (
    pattern_update,
    slope_index,
    slope_space_flops,
    slope_space_matrix,
    update_flops,
)
from morfeo_calib.tomography.mmse import mmse_reconstructor

N_WFS = 6
S = 600  # subapertures per WFS (1200 slopes)
N = 4000  # layer modes
Q = 1200  # DM modes


def _problem(seed: int = 0):
    rng = np.random.default_rng(seed)
    m = 2 * S * N_WFS
    d = rng.standard_normal((m, N)) / np.sqrt(N)
    parts = []
    for _ in range(N_WFS):
        xx, yy = rng.uniform(0.5, 2.0, S), rng.uniform(0.5, 2.0, S)
        xy = rng.uniform(-0.4, 0.4, S) * np.sqrt(xx * yy)
        parts.append(SlopeNoise(1e-2 * xx, 1e-2 * yy, 1e-2 * xy))
    prior_inv = np.arange(1, N + 1) ** (11 / 6)
    left = rng.standard_normal((Q, N)) / np.sqrt(N)
    return d, parts, prior_inv, left


def _direct(d, parts, prior_inv, left, present):
    kept, _ = slope_index([2 * S] * N_WFS, present)
    keep = [p for p, ok in zip(parts, present, strict=True) if ok]
    t0 = time.perf_counter()
    r_k, _ = mmse_reconstructor(d[kept], StackedNoise(keep), prior_inv)
    lr_k = left @ r_k
    return lr_k, time.perf_counter() - t0


def main() -> dict:
    d, parts, prior_inv, left = _problem()
    sizes = [2 * S] * N_WFS
    t0 = time.perf_counter()
    r, _ = mmse_reconstructor(d, StackedNoise(parts), prior_inv)
    lr = left @ r
    t_nominal = time.perf_counter() - t0
    t0 = time.perf_counter()
    b = slope_space_matrix(d, r)
    t_b = time.perf_counter() - t0

    figures: dict = {"size": {"slopes": d.shape[0], "layer_modes": N, "dm_modes": Q}}
    worst = 0.0
    one_pattern = {}
    for n_missing in (1, 2):
        present = [i >= n_missing for i in range(N_WFS)]
        direct, t_direct = _direct(d, parts, prior_inv, left, present)
        kept, missing = slope_index(sizes, present)
        t0 = time.perf_counter()
        got = pattern_update(b, kept, missing).apply(lr)
        t_update = time.perf_counter() - t0
        rel = float(np.linalg.norm(got - direct) / np.linalg.norm(direct))
        worst = max(worst, rel)
        one_pattern[f"{n_missing}_missing"] = {
            "direct_s": t_direct,
            "update_s": t_update,
            "speedup": t_direct / t_update,
            "relative_difference": rel,
        }
    # every pattern by update (the direct ones are extrapolated from the two measured)
    t0 = time.perf_counter()
    n_patterns = 0
    for k in (1, 2):
        for miss in itertools.combinations(range(N_WFS), k):
            present = [i not in miss for i in range(N_WFS)]
            kept, missing = slope_index(sizes, present)
            pattern_update(b, kept, missing).apply(lr)
            n_patterns += 1
    t_all_updates = time.perf_counter() - t0
    t_all_direct = (
        6 * one_pattern["1_missing"]["direct_s"] + 15 * one_pattern["2_missing"]["direct_s"]
    )
    figures.update(
        {
            "nominal_s": t_nominal,
            "slope_space_matrix_s": t_b,
            "one_pattern": one_pattern,
            "degraded_speedup": one_pattern["1_missing"]["speedup"],
            "degraded_speedup_two_missing": one_pattern["2_missing"]["speedup"],
            "node": {
                "patterns": n_patterns,
                "direct_s (nominal + 21 solves)": t_nominal + t_all_direct,
                "update_s (nominal + B + 21 updates)": t_nominal + t_b + t_all_updates,
                "ratio": (t_nominal + t_all_direct) / (t_nominal + t_b + t_all_updates),
            },
            "max_relative_difference": worst,
            "full_scale_flop_model": _full_scale_model(),
        }
    )
    write_result("degraded", figures)
    return figures


def _full_scale_model() -> dict:
    """FLOPs of one degraded pattern, direct vs update, at the MORFEO size."""
    s, n, r = 6464, 34100, 6265
    m = 6 * s
    out = {}
    for k in (1, 2):
        mk = m - k * s
        direct = mk * n * n + n**3 / 3 + 2 * n * n * mk + 2 * r * n * mk
        upd = sum(update_flops(m, n, r, k * s).values())
        out[f"{k}_missing"] = {"direct_flop": direct, "update_flop": upd, "ratio": direct / upd}
    out["slope_space_matrix_flop"] = slope_space_flops(m, n)
    return out


if __name__ == "__main__":
    print(main())
