"""Update intervals against the seed's figures (Sec. "Reconstruction Reference System and
Matrix Updates") and against closed-form geometry."""

from __future__ import annotations

import math

import pytest

from morfeo_calib.config import load_config
from morfeo_calib.config.models import Site
from morfeo_calib.schedule import geometry as g
from morfeo_calib.schedule import intervals as iv

LAT = math.radians(Site().latitude_deg)


@pytest.fixture(scope="module")
def morfeo():
    return load_config("data/configs/morfeo.yaml")


@pytest.mark.parametrize(("zenith_deg", "minutes"), [(30.0, 6.0), (60.0, 4.0)])
def test_footprint_expansion_reproduces_the_seed(zenith_deg, minutes):
    """Seed: ≈6 min at 30° and ≈4 min at 60° zenith. Assumptions: the footprint expansion
    on the highest DM (17.5 km, ELT 38.5 m, sodium at 90 km), 1/10 of a 0.5 m pitch (M4's),
    and the worst-case elevation rate ω cos φ (target on the prime vertical)."""
    t = iv.footprint_interval_s(
        38.5, 17500.0, 90000.0, math.radians(zenith_deg), 0.5, 0.1, g.max_elevation_rate(LAT)
    )
    assert t / 60.0 == pytest.approx(minutes, rel=0.15)


def test_the_two_seed_figures_scale_as_sin_z():
    r = g.max_elevation_rate(LAT)
    t30, t60 = (
        iv.footprint_interval_s(38.5, 17500.0, 90000.0, math.radians(z), 0.5, 0.1, r)
        for z in (30.0, 60.0)
    )
    assert t30 / t60 == pytest.approx(math.sin(math.radians(60)) / math.sin(math.radians(30)))


def test_lo_interval_near_zenith_is_the_seeds_8_s(morfeo):
    """2 % cross-coupling → 1.146° (seed: ≈1.15°); at a transit 1.5° from the zenith
    the field turns at ω cos φ / sin 1.5° → ≈8 s (seed: 8 s, "close to the zenith")."""
    assert math.degrees(iv.lo_angle(morfeo)) == pytest.approx(1.15, abs=0.01)
    rate = g.transit_parallactic_rate(LAT, math.radians(1.5))
    assert iv.field_interval_s(iv.lo_angle(morfeo), rate) == pytest.approx(8.0, abs=0.5)


def test_ref_angle_is_a_tenth_of_a_subaperture_at_the_edge(morfeo):
    a = iv.ref_angle(morfeo)
    d = morfeo.telescope.diameter_m
    assert 0.5 * d * a == pytest.approx(0.1 * d / 8)


def test_pfdm_rotation_dominates_the_ho_step_of_morfeo(morfeo):
    """With M4 fixed and DM2/DM1 post-focal, the rotation of the DM2 meta-pupil edge
    (21.8 m) by 1/10 of its 1.16 m pitch binds: Δh = 0.116/21.8 rad ≈ 0.305°."""
    assert iv.post_focal_dms(morfeo) == ("DM2", "DM1")
    step, plane = iv.ho_allowed_step(morfeo)
    assert plane == "DM2"
    dm2 = next(p for p in iv.ho_planes(morfeo) if p.name == "DM2")
    exp = iv.footprint_expansion_per_rad(38.5, 6500.0, 90000.0, math.radians(60.0))
    assert step == pytest.approx(0.116 / math.hypot(dm2.edge_radius_m, exp), rel=1e-12)
    assert math.degrees(step) == pytest.approx(0.305, abs=0.002)


def test_without_post_focal_rotation_the_footprint_binds(morfeo):
    cfg = morfeo.model_copy(
        update={"schedule": morfeo.schedule.model_copy(update={"post_focal_dms": ()})}
    )
    z = math.radians(30.0)
    step, plane = iv.ho_elevation_step(cfg, z)
    best = min(
        0.1 * p.pitch_m / iv.footprint_expansion_per_rad(38.5, p.distance_m, 90000.0, z)
        for p in iv.ho_planes(cfg)
        if p.distance_m > 0
    )
    assert step == pytest.approx(best)
    # narrower steps at larger zenith angles (footprint ∝ sin z)
    assert iv.ho_elevation_step(cfg, math.radians(60.0))[0] < step
