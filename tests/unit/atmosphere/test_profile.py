"""Cn² profile compression: conservation of the total and of the first moment."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.atmosphere.profile import (
    combined_r0,
    compress_config_profile,
    compress_profile,
    layer_r0,
    line_of_sight_distances,
    split_matrix,
)


def _random_profile(rng, n, top):
    heights = np.sort(rng.uniform(0.0, top, n))
    fractions = rng.random(n)
    return heights, fractions / fractions.sum()


def test_split_conserves_total_and_mean_distance_inside_span():
    rng = np.random.default_rng(3)
    heights, fractions = _random_profile(rng, 35, 15000.0)
    layers = [0.0, 1500.0, 4000.0, 9000.0, 14000.0, 20000.0]
    airmass = 1.0 / np.cos(np.deg2rad(30.0))
    cp = compress_profile(heights, fractions, layers, airmass)
    assert cp.clamped_fraction == 0.0
    assert cp.total == pytest.approx(fractions.sum(), rel=1e-14)
    z = heights * airmass
    assert cp.mean_distance_m == pytest.approx(fractions @ z / fractions.sum(), rel=1e-13)
    # per profile layer: shares sum to one and reproduce its distance
    np.testing.assert_allclose(cp.split.sum(axis=0), 1.0, rtol=0, atol=1e-14)
    np.testing.assert_allclose(np.asarray(layers) @ cp.split, z, rtol=1e-13)
    # only the two neighbouring layers receive weight
    assert np.all((cp.split > 0).sum(axis=0) <= 2)


def test_layer_exactly_on_a_reconstruction_layer_goes_there():
    s = split_matrix([0.0, 5000.0, 20000.0], [0.0, 5000.0, 20000.0])
    np.testing.assert_allclose(s, np.eye(3), atol=1e-15)


def test_unsorted_layers_and_single_layer():
    s = split_matrix([1000.0, 3000.0], [4000.0, 0.0])
    np.testing.assert_allclose(s, [[0.25, 0.75], [0.75, 0.25]])
    np.testing.assert_allclose(split_matrix([10.0, 9e4], [500.0]), [[1.0, 1.0]])
    with pytest.raises(ValueError):
        split_matrix([1.0], [100.0, 100.0])


def test_clamping_outside_the_span_conserves_total_only():
    cp = compress_profile([100.0, 30000.0], [0.5, 0.5], [1000.0, 20000.0], 1.0)
    np.testing.assert_allclose(cp.fractions, [0.5, 0.5])
    assert cp.clamped_fraction == pytest.approx(1.0)
    assert cp.mean_distance_m != pytest.approx(cp.source_mean_distance_m)


def test_line_of_sight_uses_airmass():
    np.testing.assert_allclose(line_of_sight_distances([1000.0, 2000.0], 2.0), [2000.0, 4000.0])
    with pytest.raises(ValueError):
        line_of_sight_distances([1.0], 0.9)


def test_effective_r0_reproduces_total_r0():
    f = np.array([0.5, 0.3, 0.2, 0.0])
    r = layer_r0(0.12, f)
    assert np.isinf(r[-1])
    assert combined_r0(r) == pytest.approx(0.12, rel=1e-14)
    np.testing.assert_allclose(r[:3], 0.12 * f[:3] ** -0.6)
    # unnormalised fractions are normalised
    np.testing.assert_allclose(layer_r0(0.12, 2 * f), r)


def test_wind_is_the_five_thirds_moment_and_weighted_direction():
    # two profile layers at equal weight, split onto one layer between them
    cp = compress_profile(
        [1000.0, 3000.0], [0.5, 0.5], [2000.0, 50000.0], 1.0, [10.0, 20.0], [0.0, 90.0]
    )
    c = cp.split[0] * 0.5
    expect = ((c[0] * 10 ** (5 / 3) + c[1] * 20 ** (5 / 3)) / c.sum()) ** 0.6
    assert cp.wind_speed_m_s[0] == pytest.approx(expect)
    angle = np.arctan2(c[1] * 20 ** (5 / 3), c[0] * 10 ** (5 / 3))
    assert cp.wind_direction_rad[0] == pytest.approx(angle)
    # a layer that only one profile layer feeds keeps its wind
    cp1 = compress_profile([2000.0], [1.0], [2000.0, 9000.0], 1.0, [7.0], [-90.0])
    assert cp1.wind_speed_m_s[0] == pytest.approx(7.0)
    assert cp1.wind_direction_rad[0] == pytest.approx(-np.pi / 2)
    assert cp1.wind_speed_m_s[1] == 0.0


def test_config_profile_conserves_total(morfeo_cfg):
    cp = compress_config_profile(morfeo_cfg)
    f = np.asarray(morfeo_cfg.atmosphere.cn2_fractions)
    assert len(cp.fractions) == len(morfeo_cfg.reconstruction)
    assert cp.total == pytest.approx(f.sum(), rel=1e-14)
    # the ESO profile reaches above the last layer (26.5 km x airmass > 20 km)
    assert 0.0 < cp.clamped_fraction < 0.05
    assert np.all(cp.wind_speed_m_s > 0)
