"""The high-order command-matrix chain at MORFEO size with random matrices (float32).

    Mc = Π · P · N⁻¹ Dᵀ Cn⁻¹ · F_TTF,   N = Dᵀ Cn⁻¹ D + Cφ⁻¹

Sizes come from ``data/configs/morfeo.yaml``: the valid subapertures of the six LGS WFS
(~38.6k slopes), the ten reconstruction layers (34.1k modes) and the DM modes (6265).
``D``, ``P`` and ``Π`` are random; ``Cn`` is the configured LGS noise (elongated 2×2
blocks), ``Cφ⁻¹`` a per-layer diagonal prior (KL-like modes), ``F_TTF`` the configured
tip-tilt-focus filter. The chain keeps at most ``D`` (overwritten in place by ``W D``),
``N`` (factored in place), ``P`` (overwritten by ``P N⁻¹``) and the result in memory.

Figures: ``wall_s`` (the chain, not the random set-up), ``flops`` (leading terms:
lower triangle of GᵀG n²m, Cholesky n³/3, two triangular solves 2n²r, the product 2rnm,
Π 2r²m),
``achieved_gflops = flops / wall_s``, ``gemm_gflops`` (a square sgemm measured in the
same run, before and after the chain — the mean, so that a change of machine load during
the run biases the ratio less), ``peak_rss_gib``, and LAPACK vs blocked Cholesky
GFLOP/s on one matrix.

Environment: ``MORFEO_HOCHAIN_SCALE`` (default 1: every dimension scaled by it, e.g.
0.25 for a quick run), ``MORFEO_HOCHAIN_CHOLESKY`` (``auto``: the faster of the two
measured methods, but always ``blocked`` above ``LAPACK_MAX_ORDER`` where OpenBLAS
``spotrf`` crashes; or ``lapack`` / ``blocked``), ``MORFEO_HOCHAIN_BLOCK`` (default 512).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from bench.common import peak_rss_mib, write_result

CONFIG = Path(__file__).resolve().parents[1] / "data" / "configs" / "morfeo.yaml"


def _gemm_gflops(n: int, dtype, repeats: int = 3) -> float:
    from morfeo_calib.tomography import _blas

    rng = np.random.default_rng(0)
    a = np.asfortranarray(rng.standard_normal((n, n), dtype=np.float32).astype(dtype))
    c = np.empty((n, n), dtype=dtype, order="F")
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        _blas.gemm("N", "N", 1.0, a, a, 0.0, c)
        rates.append(2.0 * n**3 / (time.perf_counter() - t0) / 1e9)
    return float(np.median(rates))


def _cholesky_gflops(n: int, dtype, block: int) -> dict:
    from morfeo_calib.tomography import _blas
    from morfeo_calib.tomography.cholesky import cholesky

    rng = np.random.default_rng(1)
    g = np.asfortranarray(rng.standard_normal((n, n), dtype=np.float32).astype(dtype))
    spd = np.empty((n, n), dtype=dtype, order="F")
    _blas.syrk("L", "N", 1.0 / n, g, 0.0, spd)
    del g
    spd[np.diag_indices(n)] += 1.0
    out = {"n": n}
    work = np.empty_like(spd, order="F")
    for method in ("lapack", "blocked", "lapack", "blocked"):
        work[...] = spd
        t0 = time.perf_counter()
        cholesky(work, method=method, block=block, overwrite_a=True)
        rate = n**3 / 3.0 / (time.perf_counter() - t0) / 1e9
        out[f"{method}_gflops"] = max(out.get(f"{method}_gflops", 0.0), rate)
    return out


def _inputs(scale: float, rng: np.random.Generator):
    from morfeo_calib.config import load_config
    from morfeo_calib.sensors.noise import SlopeNoise, StackedNoise, noise_covariance
    from morfeo_calib.tomography.ttf import TTFFilter, lgs_ttf_filter

    cfg = load_config(CONFIG)
    full = noise_covariance(cfg, "lgs")
    ttf_full = lgs_ttf_filter(cfg)
    parts, centres = [], []
    for p, seg in zip(full.parts, ttf_full.segments, strict=True):
        k = max(8, round(p.n_subap * scale))
        parts.append(SlopeNoise(p.xx[:k], p.yy[:k], p.xy[:k]))
        n = p.n_subap
        sig = seg.signatures
        centres.append(np.column_stack([sig[:n, 2], sig[n:, 2]])[:k])
    noise = StackedNoise(parts)
    ttf = TTFFilter.from_centres(centres)
    layer_modes = [max(4, round(ly.n_modes * scale)) for ly in cfg.reconstruction]
    n_dm = max(4, round(sum(dm.n_modes for dm in cfg.dms) * scale))
    prior = np.concatenate(
        [1e14 * (1.0 + np.arange(k)) ** (11.0 / 6.0) * (1.0 + 0.1 * rng.random(k))
         for k in layer_modes]
    )  # fmt: skip
    return noise, ttf, prior, n_dm


def _random_c(shape, dtype, rng, chunk_rows: int = 1024) -> np.ndarray:
    a = np.empty(shape, dtype=dtype)
    for i in range(0, shape[0], chunk_rows):
        rng.standard_normal(out=a[i : i + chunk_rows], dtype=dtype)
    return a


def main() -> dict:
    from morfeo_calib.projection.command import command_matrix_projected
    from morfeo_calib.tomography.cholesky import LAPACK_MAX_ORDER

    scale = float(os.environ.get("MORFEO_HOCHAIN_SCALE", "1.0"))
    choice = os.environ.get("MORFEO_HOCHAIN_CHOLESKY", "auto")
    block = int(os.environ.get("MORFEO_HOCHAIN_BLOCK", "512"))
    dtype = np.float32
    rng = np.random.default_rng(2026)

    n_gemm = max(1024, round(8192 * min(1.0, 2 * scale)))
    gemm_before = _gemm_gflops(n_gemm, dtype)
    noise, ttf, prior, n_dm = _inputs(scale, rng)
    m, n = noise.n_slopes, prior.size
    chol = _cholesky_gflops(min(n, 16384), dtype, block)
    method = choice
    if choice == "auto":
        faster = "blocked" if chol["blocked_gflops"] > chol["lapack_gflops"] else "lapack"
        method = faster if n <= LAPACK_MAX_ORDER else "blocked"

    t0 = time.perf_counter()
    d = _random_c((m, n), dtype, rng)
    p = _random_c((n_dm, n), dtype, rng)
    pi = (np.eye(n_dm) + 0.01 * rng.standard_normal((n_dm, n_dm))).astype(dtype)
    setup_s = time.perf_counter() - t0

    t0 = time.perf_counter()
    mc, diag = command_matrix_projected(
        d, noise, prior, p, pi=pi, ttf=ttf, dtype=dtype, method=method, block=block,
        overwrite_d=True, overwrite_p=True,
    )  # fmt: skip
    wall = time.perf_counter() - t0
    del d, p
    gemm_after = _gemm_gflops(n_gemm, dtype)
    gemm = 0.5 * (gemm_before + gemm_after)
    flops = dict(diag.flops)
    flops["pi"] = 2.0 * n_dm * n_dm * m
    total = float(sum(flops.values()))
    steps = {
        k: {"s": diag.timings_s[k], "gflops": flops[k] / diag.timings_s[k] / 1e9}
        for k in ("normal", "cholesky", "solve", "product")
        if k in diag.timings_s and diag.timings_s[k] > 0
    }
    result = {
        "scale": scale,
        "dtype": "float32",
        "n_slopes": m,
        "n_layer_modes": n,
        "n_dm_modes": n_dm,
        "cholesky_method": method,
        "block": block,
        "wall_s": wall,
        "setup_s": setup_s,
        "peak_rss_gib": peak_rss_mib() / 1024.0,
        "flops": total,
        "achieved_gflops": total / wall / 1e9,
        "gemm_gflops": gemm,
        "gemm_gflops_before_after": [gemm_before, gemm_after],
        "gemm_n": n_gemm,
        "ratio_to_gemm": total / wall / 1e9 / gemm,
        "steps": steps,
        "timings_s": diag.timings_s,
        "cholesky_compare": chol,
        "condition_estimate": diag.condition_estimate,
        "chol_diag_min": diag.chol_diag_min,
        "chol_diag_max": diag.chol_diag_max,
        "residual": diag.residual,
        "mc_finite": bool(np.isfinite(mc).all()),
    }
    name = "hochain" if scale == 1.0 else f"hochain_scale{scale:g}"
    write_result(name, result)
    return result


if __name__ == "__main__":
    print(main())
