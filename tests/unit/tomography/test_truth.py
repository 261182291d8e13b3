"""Ref reconstructor: layer modes from the Ref WFS, one reduced matrix per validity pattern."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.multirate.lut import all_patterns
from morfeo_calib.tomography.truth import (
    ref_interaction,
    ref_lut,
    ref_mode_counts,
    ref_priority,
    ref_reconstructor,
    ref_weights,
)


@pytest.fixture(scope="module")
def system(mini_cfg):
    return ref_interaction(mini_cfg), ref_lut(mini_cfg)


def test_shapes(mini_cfg, system):
    (d, slices, counts), _ = system
    assert counts == ref_mode_counts(mini_cfg) == [50, 50, 40]
    assert d.shape == (sum(s.stop - s.start for s in slices), 140)
    assert ref_weights(mini_cfg).shape == (d.shape[0],)
    assert sorted(ref_priority(counts)) == list(range(140))
    assert ref_priority(counts)[:3] == [0, 50, 100]


def test_every_pattern_exact_and_zero_elsewhere(system):
    (d, slices, _), lut = system
    rng = np.random.default_rng(7)
    for p in all_patterns(3):
        r = lut.matrices[p]
        obs = list(lut.observed[p])
        rows = np.concatenate(
            [np.arange(s.start, s.stop) for s, v in zip(slices, p, strict=True) if v]
        )
        assert 0 < len(obs) <= np.linalg.matrix_rank(d[rows])
        assert np.linalg.cond(d[np.ix_(rows, obs)]) < 1e3
        x = np.zeros(d.shape[1])
        x[obs] = rng.standard_normal(len(obs)) * 1e-7
        np.testing.assert_allclose(r @ (d @ x), x, rtol=0, atol=1e-10 * 1e-7)
        assert np.all(np.delete(r, obs, axis=0) == 0.0)
        for s, v in zip(slices, p, strict=True):
            if not v:
                assert np.all(r[:, s] == 0.0)


def test_degradation_with_fewer_ngs(system):
    (_, slices, _), lut = system
    n = {p: len(lut.observed[p]) for p in all_patterns(3)}
    n_slopes_one = slices[0].stop - slices[0].start
    for p, k in n.items():
        if sum(p) == 1:
            assert k <= n_slopes_one
        if sum(p) == 2:
            singles = [
                q for q in n if sum(q) == 1 and all(a <= b for a, b in zip(q, p, strict=True))
            ]
            assert all(k > n[q] for q in singles)
            assert n[(True, True, True)] > k


def test_single_call_matches_lut(mini_cfg, system):
    _, lut = system
    r, obs = ref_reconstructor(mini_cfg, (True, False, True))
    assert obs == lut.observed[(True, False, True)]
    np.testing.assert_allclose(r, lut.matrices[(True, False, True)], rtol=1e-12, atol=0)
