"""The loop's running accumulators against whole-series computations (scipy's Welch, the
quarter RMS ratio of the series, the block means)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import welch

from morfeo_calib.runner.loop_metrics import DecimatedSeries, QuarterGrowth, WelchPSD


@pytest.mark.parametrize(("n", "nperseg"), [(1000, 128), (517, 128), (90, 128), (301, 64)])
def test_welch_accumulator_matches_scipy(n, nperseg):
    x = np.random.default_rng(n).standard_normal((n, 5)).cumsum(axis=0)
    acc = WelchPSD(5, 500.0, n, nperseg)
    for row in x:
        acc.push(row)
    got = acc.result()
    f, p = welch(x, fs=500.0, nperseg=min(n, nperseg), axis=0, detrend="constant")
    np.testing.assert_allclose(got.frequency_hz, f, rtol=1e-14)
    np.testing.assert_allclose(got.psd, p, rtol=1e-10)


def test_welch_accumulator_of_a_run_stopped_early_is_welch_of_what_ran():
    x = np.random.default_rng(1).standard_normal((700, 3))
    for stop in (40, 300):  # before the first segment; after a few
        acc = WelchPSD(3, 100.0, planned=700)
        for row in x[:stop]:
            acc.push(row)
        f, p = welch(x[:stop], fs=100.0, nperseg=min(stop, 128), axis=0, detrend="constant")
        np.testing.assert_allclose(acc.result().psd, p, rtol=1e-10)
    acc = WelchPSD(3, 100.0, planned=700)
    for row in x[:10]:
        acc.push(row)
    assert acc.result() is None  # fewer than 16 samples
    acc.push(np.array([1.0, math.nan, 0.0]))
    assert acc.result() is None


def test_quarter_growth_is_the_ratio_of_the_quarters_rms():
    x = np.random.default_rng(2).standard_normal(203) * np.linspace(1, 3, 203)
    g = QuarterGrowth(203)
    for v in x:
        g.push(float(v))
    q = 203 // 4
    expect = math.sqrt(np.mean(x[-q:] ** 2)) / math.sqrt(np.mean(x[:q] ** 2))
    assert g.value() == pytest.approx(expect, rel=1e-12)
    short = QuarterGrowth(10)
    short.push(1.0)
    assert short.value() == math.inf  # stopped short of its planned length


def test_decimated_series_is_exact_then_block_means():
    t = np.arange(1000) * 0.002
    v = np.random.default_rng(3).standard_normal(1000)
    exact = DecimatedSeries(1024)
    small = DecimatedSeries(64)
    for a, b in zip(t, v, strict=True):
        exact.push(float(a), float(b))
        small.push(float(a), float(b))
    et, ev = exact.arrays()
    np.testing.assert_array_equal(et, t)
    np.testing.assert_array_equal(ev, v)
    st, sv = small.arrays()
    assert small.block == 16 and st.size <= 64
    full = 1000 // 16
    np.testing.assert_allclose(sv[:full], v[: 16 * full].reshape(full, 16).mean(axis=1))
    np.testing.assert_allclose(st[:full], t[: 16 * full].reshape(full, 16).mean(axis=1))
    np.testing.assert_allclose(sv[full:], [v[16 * full :].mean()])
