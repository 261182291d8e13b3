"""LUT axes and interpolation (ncpa/axes.py): exact on multilinear functions, periodic in
derotation, no extrapolation beyond the margins, and an error bound that holds."""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.ncpa.axes import (
    AxisOutOfRange,
    LUTAxes,
    interpolate,
    interpolation_error,
    weights,
)


def _axes(step=30.0, margin_el=2.0, margin_na=1000.0):
    return LUTAxes(
        np.array([30.0, 50.0, 70.0, 90.0]),
        np.arange(0.0, 360.0, step),
        np.array([85e3, 90e3, 100e3]),
        margin_el,
        margin_na,
    )


def _table(axes, f):
    n = axes.nodes()
    return np.asarray(f(n[..., 0], n[..., 1], n[..., 2]))[..., None]


def test_trilinear_is_exact_on_a_multilinear_function_inside_a_cell():
    ax = _axes()

    # linear in elevation and sodium, and linear in derotation inside one cell [60°, 90°]
    def f(e, r, h):
        return (1 + 0.03 * e) * (2 - 1e-5 * h) * (1 + 0.01 * r)

    t = _table(ax, f)
    for e, r, h in [(41.3, 71.0, 87e3), (30.0, 60.0, 100e3), (89.9, 89.0, 95e3)]:
        got = interpolate(t, weights(ax, e, r, h))[0]
        assert got == pytest.approx(f(e, r, h), rel=1e-12)


def test_derotation_is_periodic():
    ax = _axes()
    t = _table(ax, lambda e, r, h: np.cos(np.radians(r)) + 0 * e)
    # 345° lies between the last node (330°) and 360° ≡ 0°
    w = weights(ax, 50.0, 345.0, 90e3)
    assert {n[1] for n in w.nodes} == {11, 0}
    lin = 0.5 * (math.cos(math.radians(330)) + 1.0)
    assert interpolate(t, w)[0] == pytest.approx(lin, rel=1e-12)
    for r in (345.0, -15.0, 705.0):
        assert interpolate(t, weights(ax, 50.0, r, 90e3))[0] == pytest.approx(lin, rel=1e-12)


def test_outside_the_margin_is_refused_inside_it_clamped():
    ax = _axes()
    t = _table(ax, lambda e, r, h: e + 0 * r + 0 * h)
    with pytest.raises(AxisOutOfRange, match="elevation 92.5"):
        weights(ax, 92.5, 0.0, 90e3)
    with pytest.raises(AxisOutOfRange, match="sodium altitude 83000"):
        weights(ax, 60.0, 0.0, 83e3)
    with pytest.raises(AxisOutOfRange, match="finite"):
        weights(ax, math.nan, 0.0, 90e3)
    w = weights(ax, 28.5, 0.0, 84.5e3)
    assert w.clamped == ("elevation", "sodium_altitude")
    assert interpolate(t, w)[0] == pytest.approx(30.0)  # the edge value, not extrapolated
    assert ax.inside(28.1, 90e3) and not ax.inside(27.9, 90e3)


@pytest.mark.parametrize("elevation", [91.5, 90.0 + 1e-9, 0.0, -0.5, math.inf])
def test_an_elevation_beyond_the_zenith_or_horizon_is_refused_not_clamped(elevation):
    """Issue 30: 91.5° lay within the 90° node's 2° margin and was clamped to 90°; an
    elevation is in (0°, 90°] whatever the table's margin."""
    ax = _axes()
    with pytest.raises(AxisOutOfRange, match="not a finite elevation in"):
        weights(ax, elevation, 0.0, 90e3)
    assert not ax.inside(elevation, 90e3)
    assert weights(ax, 90.0, 0.0, 90e3).clamped == ()  # the zenith itself is a node


@pytest.mark.parametrize("sodium", [0.0, -5e3, math.nan])
def test_a_non_positive_sodium_altitude_is_refused(sodium):
    ax = _axes(margin_na=1e9)  # a margin that would otherwise take any altitude
    with pytest.raises(AxisOutOfRange, match="sodium altitude"):
        weights(ax, 50.0, 0.0, sodium)


def test_error_bound_holds_and_is_tight_for_a_smooth_table():
    """cos(2ρ)·(1 + sin el) on 30° derotation steps: the estimated bound h²|f''|/8 covers
    the true linear-interpolation error at the cell centres and is within 2× of it."""
    ax = _axes(step=30.0)

    def f(e, r, h):
        return np.cos(2 * np.radians(r)) * (1 + np.sin(np.radians(e))) + 0 * h

    t = _table(ax, f)
    bound = interpolation_error(t)
    worst_ratio = []
    for i, e in enumerate(ax.elevation_deg):
        for j, r in enumerate(ax.derotation_deg):
            rc = r + 15.0
            err = abs(interpolate(t, weights(ax, e, rc, 90e3))[0] - f(e, rc, 0.0))
            b = max(bound[i, j, 1], bound[i, (j + 1) % 12, 1])
            assert err <= b * 1.05 + 1e-12
            if err > 1e-3:
                worst_ratio.append(b / err)
    assert worst_ratio and max(worst_ratio) < 2.0, worst_ratio


def test_axes_refuse_bad_nodes():
    with pytest.raises(ValueError, match="increase"):
        LUTAxes(np.array([50.0, 40.0]), np.arange(4) * 90.0, np.array([9e4]))
    with pytest.raises(ValueError, match="derotation"):
        LUTAxes(np.array([40.0, 50.0]), np.array([0.0, 100.0, 200.0]), np.array([9e4]))
