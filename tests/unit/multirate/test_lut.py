"""Validity-pattern LUTs: one matrix per pattern, exact on observed modes, zero elsewhere."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.multirate.lut import (
    all_patterns,
    build_lut,
    dc_weights,
    fast_pattern,
    observable_modes,
)


def _system(seed=0):
    """Three sensors of 4 slopes, 6 modes; sensor 2 alone sees mode 5."""
    rng = np.random.default_rng(seed)
    d = np.zeros((12, 6))
    d[:, :3] = rng.standard_normal((12, 3))  # seen by all
    d[0:4, 3] = rng.standard_normal(4)  # mode 3 only on sensor 0
    d[4:8, 4] = rng.standard_normal(4)  # mode 4 only on sensor 1
    d[8:12, 5] = rng.standard_normal(4)
    slices = [slice(0, 4), slice(4, 8), slice(8, 12)]
    return d, slices


def test_every_pattern_has_an_exact_matrix():
    d, slices = _system()
    w = np.linspace(1.0, 2.0, 12)
    lut = build_lut(d, slices, w)
    assert len(lut.matrices) == 7 == len(all_patterns(3))
    rng = np.random.default_rng(3)
    for p, r in lut.matrices.items():
        assert r.shape == (6, 12)
        obs = lut.observed[p]
        expected = {0, 1, 2} | {3 + k for k in range(3) if p[k]}
        assert set(obs) == expected
        x = np.zeros(6)
        x[list(obs)] = rng.standard_normal(len(obs))
        y = d @ x
        est = r @ y
        np.testing.assert_allclose(est, x, atol=1e-10)
        absent = [k for k in range(3) if not p[k]]
        for k in absent:
            assert np.all(r[:, slices[k]] == 0.0)


def test_dependent_modes_are_dropped():
    d, slices = _system()
    d[:, 2] = d[:, 0] + 2 * d[:, 1]
    assert observable_modes(d) == (0, 1, 3, 4, 5)
    assert observable_modes(d, priority=[2, 1, 0, 3, 4, 5]) == (1, 2, 3, 4, 5)


def test_fast_rule_and_selector():
    d, slices = _system()
    lut = build_lut(d, slices, rates_hz=[500.0, 100.0, 40.0])
    assert fast_pattern((True, True, True), [500.0, 100.0, 40.0]) == (True, True, False)
    assert fast_pattern((False, True, True), [500.0, 100.0, 40.0]) == (False, True, True)
    assert fast_pattern((True, True, True), [500.0, 50.0, 49.9]) == (True, True, False)
    assert lut.select((True, True, True)) is lut.matrices[(True, True, False)]
    assert lut.select((False, True, True)) is lut.matrices[(False, True, True)]
    assert np.all(lut.select((False, False, False)) == 0.0)


def test_dc_weights():
    np.testing.assert_allclose(dc_weights((True, True, True)), [1 / 3] * 3)
    np.testing.assert_allclose(dc_weights((True, False, True), [1.0, 1.0, 3.0]), [0.75, 0, 0.25])
    with pytest.raises(ValueError):
        dc_weights((False, False))


def _pair_system(old_fraction):
    """Two generic modes, then a degenerate pair (2, 3): member 2 is ``old_fraction`` × mode
    0 plus ``1 − old_fraction`` × new signal, member 3 new."""
    rng = np.random.default_rng(11)
    d = rng.standard_normal((20, 4))
    d[:, 2] = old_fraction * d[:, 0] + (1 - old_fraction) * rng.standard_normal(20)
    return d


def _rotated(d, theta, pair=(2, 3)):
    c, s = np.cos(theta), np.sin(theta)
    out = d.copy()
    out[:, list(pair)] = d[:, list(pair)] @ np.array([[c, -s], [s, c]])
    return out


def test_a_degenerate_pair_is_kept_or_dropped_whole_whatever_its_rotation():
    from morfeo_calib.multirate.lut import reduced_reconstructor

    thetas = np.linspace(0.0, np.pi, 13)
    w = np.linspace(1.0, 3.0, 20)
    # member 2 is 95 % old signal: mode by mode, the greedy test keeps one member of the
    # pair, member 3 at θ = 0 but the rotated member 2 at 45° — another combination: the
    # selection depends on the basis inside the pair
    d = _pair_system(0.95)
    assert observable_modes(d, w, rtol=0.3) == (0, 1, 3)
    assert observable_modes(_rotated(d, np.pi / 4), w, rtol=0.3) == (0, 1, 2)
    # as a group the pair is dropped whole, at every rotation (one combination is old)
    for t in thetas:
        assert observable_modes(_rotated(d, t), w, rtol=0.3, groups=[(2, 3)]) == (0, 1), t
    # a pair with plenty of new signal in every combination is kept whole at every angle,
    # and its reconstruction (the weighted projector D_o R_o) does not depend on the angle
    d = _pair_system(0.2)
    slices = [slice(0, 20)]
    ref = None
    for t in thetas:
        dt = _rotated(d, t)
        r, obs = reduced_reconstructor(dt, slices, (True,), w, rtol=0.3, groups=[(2, 3)])
        assert obs == (0, 1, 2, 3), t
        proj = dt[:, list(obs)] @ r[list(obs)]
        ref = proj if ref is None else ref
        np.testing.assert_allclose(proj, ref, atol=1e-12)
    # the group is visited at its first member's priority: first, the pair is new signal
    # and kept whole, mode 0 (95 % in member 2) is then the one dropped
    assert observable_modes(_pair_system(0.95), w, [3, 0, 1, 2], 0.3, [(2, 3)]) == (1, 2, 3)


def test_groups_keep_the_singleton_rule_and_drop_an_invisible_combination():
    d, _ = _system()
    w = np.linspace(1.0, 2.0, 12)
    assert observable_modes(d, w, rtol=0.3, groups=[]) == observable_modes(d, w, rtol=0.3)
    d[:, 4] = 2.0 * d[:, 3]  # a combination of the pair (3, 4) gives no signal at all
    assert observable_modes(d, w, groups=[(3, 4)]) == (0, 1, 2, 5)
    with pytest.raises(ValueError, match="mode 3 is in two groups"):
        observable_modes(d, groups=[(3, 4), (3, 5)])
