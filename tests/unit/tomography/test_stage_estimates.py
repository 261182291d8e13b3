"""The plan's FLOP and memory figures of the HO tomography follow the method: each
estimate equals an analytic count written out here for the mini sizes."""

from __future__ import annotations

import itertools

from morfeo_calib.config import derived
from morfeo_calib.pipeline.build import elevation_nodes, plan
from morfeo_calib.pipeline.registry import default_graph


class _Empty:
    def has(self, key: str) -> bool:
        return False


def _sizes(cfg):
    m_w = [derived.n_slopes(cfg, w) for w in cfg.wfs if w.kind == "lgs"]
    n = sum(ly.n_modes for ly in cfg.reconstruction)
    r = sum(d.n_modes for d in cfg.dms)
    b = 4 if cfg.compute.dtype == "float32" else 8
    return m_w, n, r, b


def _items(cfg, stage):
    items = plan(cfg, default_graph(), _Empty(), [stage], elevation_nodes(cfg))
    return [it for it in items if it.stage.name == stage]


def test_reconstructor_estimate_is_normal_cholesky_and_solve(mini_cfg):
    m_w, n, _, b = _sizes(mini_cfg)
    m = sum(m_w)
    (it,) = _items(mini_cfg, "reconstructor")
    assert it.estimate.flops == m * n * n + n**3 / 3 + 2 * n * n * m
    # D (input) and D̃ while stacking; then D is released: D̃→G→R and N
    assert it.estimate.memory_bytes == b * (m * n + max(m * n, n * n))


def test_slope_space_estimate_is_the_lower_blocks_only(mini_cfg):
    """Every WFS is narrower than a panel on mini: the 21 lower WFS-pair blocks, in
    full — ``n (m² + Σ m_w²)``, against ``2 m² n`` for the general ``D̃ R``."""
    m_w, n, _, b = _sizes(mini_cfg)
    m = sum(m_w)
    assert max(m_w) <= 1024
    (it,) = _items(mini_cfg, "slope_space_matrix")
    assert it.estimate.flops == n * (m * m + sum(s * s for s in m_w))
    assert it.estimate.flops < 0.6 * 2 * m * m * n
    # R throughout; D shrinks WFS by WFS as the lower blocks of B̂ grow: the peak is
    # above R + the blocks and below the old bound R + D + all blocks + G_w + R_v W⁻¹
    lower = sum(m_w[i] * m_w[j] for i in range(6) for j in range(i + 1))
    mem = it.estimate.memory_bytes
    assert b * (m * n + lower) < mem < b * (2 * m * n + lower + 2 * max(m_w) * n)
    last = m_w[-1]  # at the last WFS: no D left but G_5; every block done
    assert mem >= b * (m * n + last * n + max(m_w) * n + lower)


def test_degraded_estimate_follows_each_pattern(mini_cfg):
    """Per pattern: Cholesky ``|M|³/3``, λ_min by 21 solves with 8 right-hand sides
    ``2·21·8 |M|²``, the solve
    with ``r`` right-hand sides ``2 r |M|²``, the product ``2 r |M| |K|``, the TTF
    filter ``12 r |K|`` and the POLC ``2 r² |K|``."""
    m_w, _, r, _ = _sizes(mini_cfg)
    m = sum(m_w)
    items = _items(mini_cfg, "degraded_command_matrix")
    assert len(items) == 21
    want = {}
    for k in (1, 2):
        for missing in itertools.combinations(range(6), k):
            nm = sum(m_w[i] for i in missing)
            kk = m - nm
            f = nm**3 / 3 + 2 * 21 * 8 * nm**2 + 2 * r * nm**2 + 2 * r * nm * kk
            want[tuple(i not in missing for i in range(6))] = f + 12 * r * kk + 2 * r * r * kk
    for it in items:
        assert it.estimate.flops == want[tuple(it.conditions["lgs_validity"])]
    assert "degraded_reconstructor" not in default_graph().names()
