"""Half-scale MORFEO shape in float32: the degraded command matrix by update equals the
direct float64 MMSE solve over the valid LGS to ≤ 1e-4 relative (``fullscale``: minutes).

A synthetic split-tomography problem with the full-scale proportions halved — six LGS
WFS of 1612 subapertures (19 344 slopes), 17 050 layer modes, 3133 DM modes, correlated
2×2 noise blocks, a von Kármán-like diagonal prior — stored and updated in float32 (the
configured full-scale dtype), checked against the direct float64 solve. Float32 itself
(the direct solve in float32) is reported alongside.
"""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.sensors.noise import SlopeNoise, StackedNoise
from morfeo_calib.tomography.degraded import degraded_command, slope_index, slope_space_blocks
from morfeo_calib.tomography.mmse import mmse_reconstructor, projected_reconstructor

pytestmark = pytest.mark.fullscale

S, N, Q = 1612, 17050, 3133


def _problem(seed: int = 0):
    rng = np.random.default_rng(seed)
    m = 12 * S
    d = rng.standard_normal((m, N)) / np.sqrt(N)
    parts = []
    for _ in range(6):
        xx, yy = rng.uniform(0.5, 2.0, S), rng.uniform(0.5, 2.0, S)
        xy = rng.uniform(-0.4, 0.4, S) * np.sqrt(xx * yy)
        parts.append(SlopeNoise(1e-2 * xx, 1e-2 * yy, 1e-2 * xy))
    prior_inv = np.arange(1, N + 1) ** (11 / 6)
    left = rng.standard_normal((Q, N)) / np.sqrt(N)
    return d, parts, prior_inv, left


@pytest.mark.parametrize("missing", [(0,), (1, 4)])
def test_float32_update_equals_the_direct_solve_at_half_scale(missing):
    d, parts, prior_inv, left = _problem()
    sizes = [p.n_slopes for p in parts]
    present = [i not in missing for i in range(6)]
    kept, _ = slope_index(sizes, present)
    keep = StackedNoise([p for p, ok in zip(parts, present, strict=True) if ok])
    want, _ = projected_reconstructor(d[kept], keep, prior_inv, left)  # float64 oracle
    d32, left32 = d.astype(np.float32), left.astype(np.float32)
    direct32, _ = projected_reconstructor(d32[kept], keep, prior_inv, left32, dtype=np.float32)
    r32, _ = mmse_reconstructor(
        np.array(d32, order="F"), StackedNoise(parts), prior_inv, dtype=np.float32, overwrite_d=True
    )
    off = np.cumsum([0, *sizes])
    blocks, _ = slope_space_blocks(lambda w: np.array(d32[off[w] : off[w + 1]]), r32, parts)
    got = degraded_command(left32 @ r32, blocks, parts, present).q
    rel = np.linalg.norm(got - want) / np.linalg.norm(want)
    rel_direct32 = np.linalg.norm(direct32 - want) / np.linalg.norm(want)
    print(f"missing {missing}: update {rel:.3g}, direct float32 {rel_direct32:.3g}")
    assert rel <= 1e-4, (rel, rel_direct32)
