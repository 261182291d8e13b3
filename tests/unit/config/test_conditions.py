"""The one elevation ↔ zenith-angle conversion and the node conditions type."""

from __future__ import annotations

import pytest

from morfeo_calib.config.conditions import Conditions, elevation_from_zenith, zenith_from_elevation
from morfeo_calib.pipeline.build import elevation_nodes


def test_conversion_is_an_involution_and_complementary():
    for el in (10.5, 30.0, 60.0, 90.0):
        z = zenith_from_elevation(el)
        assert el + z == 90.0
        assert elevation_from_zenith(z) == el
    assert Conditions(60.0).zenith_angle_deg == 30.0
    assert Conditions.from_zenith(45.0) == Conditions(45.0)


def test_config_node_and_range(mini_cfg):
    c = Conditions.of_config(mini_cfg)
    assert c.zenith_angle_deg == pytest.approx(mini_cfg.atmosphere.zenith_angle_deg)
    assert elevation_nodes(mini_cfg) == [c.as_node()]
    assert Conditions.from_node({}, mini_cfg) == c
    assert Conditions.from_node({"elevation_deg": 70}, mini_cfg) == Conditions(70.0)
    with pytest.raises(ValueError, match=r"elevation 10° is outside \(10°, 90°\]"):
        Conditions(10.0).check()
