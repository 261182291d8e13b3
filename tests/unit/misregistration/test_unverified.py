"""Issue 30: a DM's estimate that nothing cross-checks is flagged ``unverified`` in the
product (one measurement pair, or a pair without a noise statement)."""

from __future__ import annotations

import numpy as np

from morfeo_calib.misregistration.measurement import MeasuredInteraction
from morfeo_calib.misregistration.parameters import PairEstimate
from morfeo_calib.misregistration.product import EstimationOutcome, to_product, unverified_dms
from morfeo_calib.optics.misregistration import Misregistration


def _pair(wfs, dm, valid=True, unverified=None):
    return PairEstimate(
        wfs, dm, ("shift_x",), Misregistration(), np.eye(1) * 1e-6, valid, "", True, 3, 0,
        np.ones(2), (), 0.9, 0.0, unverified=unverified,
    )  # fmt: skip


def test_one_pair_per_dm_is_unverified_two_are_not():
    pairs = [_pair("LGSWFS1", "M4"), _pair("LGSWFS1", "DM2"), _pair("LGSWFS2", "DM2")]
    out = unverified_dms(pairs, ["M4", "DM2"])
    assert set(out) == {"M4"}
    assert "seen by 1 measurement pair (LGSWFS1/M4)" in out["M4"]


def test_an_invalid_second_pair_does_not_cross_check():
    pairs = [_pair("LGSWFS1", "M4"), _pair("LGSWFS2", "M4", valid=False)]
    assert "seen by 1 measurement pair" in unverified_dms(pairs, ["M4"])["M4"]


def test_a_pair_without_a_noise_statement_makes_its_dm_unverified():
    pairs = [_pair("LGSWFS1", "M4", unverified="no noise statement"), _pair("LGSWFS2", "M4")]
    assert unverified_dms(pairs, ["M4"]) == {"M4": "LGSWFS1/M4: no noise statement"}


def test_the_flag_is_a_field_of_the_product(mini_cfg):
    outcome = EstimationOutcome(
        pairs=(_pair("LGSWFS1", "M4"),),
        combined=None,
        dm_estimates={"M4": Misregistration(shift_x_m=0.1)},
        valid=True,
        reasons=(),
        zenith_angle_deg=30.0,
        dm_std_pitch={"M4": 0.01},
        unverified={"M4": "seen by 1 measurement pair"},
    )
    meas = [MeasuredInteraction("LGSWFS1", "M4", (5, 6), np.ones((4, 2)), 30.0)]
    p = to_product(mini_cfg, outcome, meas, source="test")
    assert p.metadata["dms"]["M4"]["unverified"] == "seen by 1 measurement pair"
    assert p.metadata["unverified"] == ["M4: seen by 1 measurement pair"]
    assert p.metadata["pairs"]["LGSWFS1/M4"]["unverified"] is None
