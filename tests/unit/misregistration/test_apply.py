"""Which estimate ``build`` applies: latest valid, same geometry, beyond the threshold."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from morfeo_calib.config.models import DMMisregistration
from morfeo_calib.misregistration.apply import (
    EstimateRefused,
    as_config,
    effective_config,
    latest_valid_estimate,
)
from morfeo_calib.misregistration.measurement import MeasuredInteraction
from morfeo_calib.misregistration.product import (
    EstimationOutcome,
    geometry_sha256,
    to_product,
)
from morfeo_calib.optics.misregistration import Misregistration
from morfeo_calib.products.store import Store


def _product(cfg, dms: dict, valid=True, salt=0.0, std_pitch=0.01, unverified=None):
    outcome = EstimationOutcome(
        pairs=(),
        combined=None,
        dm_estimates=dms,
        valid=valid,
        reasons=() if valid else ("LGSWFS1/M4: diverged",),
        zenith_angle_deg=30.0,
        dm_std_pitch={} if std_pitch is None else {d: std_pitch for d in dms},
        unverified=dict(unverified or {}),
    )
    meas = [MeasuredInteraction("LGSWFS1", "M4", (5, 6), np.full((4, 2), 1.0 + salt), 30.0)]
    return to_product(cfg, outcome, meas, source="test")


def test_no_estimate_keeps_the_configuration(mini_cfg, tmp_path):
    cfg, notes = effective_config(mini_cfg, Store(tmp_path / "s"))
    assert cfg is mini_cfg and notes == []


def test_estimate_beyond_threshold_replaces_the_placement_and_freezes_the_truth(mini_cfg, tmp_path):
    store = Store(tmp_path / "s")
    m4 = Misregistration(
        shift_x_m=0.4, rotation_rad=math.radians(0.2)
    )  # 0.5 pitch of M4, plus a rotation
    dm2 = Misregistration(shift_y_m=0.016)  # 0.01 pitch of DM2: below 0.1
    store.write(_product(mini_cfg, {"M4": m4, "DM2": dm2}))
    cfg, notes = effective_config(mini_cfg, store)
    by_dm = {n.dm: n for n in notes}
    assert by_dm["M4"].applied and by_dm["M4"].displacement_pitch > 0.5
    assert not by_dm["DM2"].applied
    assert by_dm["DM2"].displacement_pitch == pytest.approx(0.01, rel=1e-6)
    m = {d.name: d.misregistration for d in cfg.dms}
    assert m["M4"].shift_x_m == pytest.approx(0.4)
    assert m["M4"].rotation_deg == pytest.approx(0.2)
    assert m["DM2"] == DMMisregistration()
    # the simulated telescope keeps what the file said (M4 truly at zero)
    assert cfg.validation.true_dm_misregistration == {"M4": DMMisregistration()}
    assert geometry_sha256(cfg) == geometry_sha256(mini_cfg)


def test_invalid_and_foreign_estimates_are_not_applied(mini_cfg, tmp_path):
    store = Store(tmp_path / "s")
    store.write(_product(mini_cfg, {"M4": Misregistration(shift_x_m=0.4)}, valid=False))
    other = mini_cfg.model_copy(
        update={"telescope": mini_cfg.telescope.model_copy(update={"pupil_samples": 96})}
    )
    store.write(_product(other, {"M4": Misregistration(shift_x_m=0.4)}, salt=1.0))
    assert latest_valid_estimate(mini_cfg, store) is None
    cfg, notes = effective_config(mini_cfg, store)
    assert cfg is mini_cfg
    (note,) = notes
    assert isinstance(note, EstimateRefused) and not note.applied
    assert "invalid: LGSWFS1/M4: diverged" in note.describe()
    assert "no estimate applied" in note.describe()


def test_an_invalid_newest_estimate_blocks_an_older_valid_one(mini_cfg, tmp_path):
    store = Store(tmp_path / "s")
    store.write(_product(mini_cfg, {"M4": Misregistration(shift_x_m=0.4)}, salt=1.0))
    store.write(_product(mini_cfg, {"M4": Misregistration(shift_x_m=0.3)}, valid=False))
    assert latest_valid_estimate(mini_cfg, store) is not None
    cfg, notes = effective_config(mini_cfg, store)
    assert cfg is mini_cfg and [n.applied for n in notes] == [False]
    assert "invalid" in notes[0].reason


@pytest.mark.parametrize(
    "std, match", [(0.06, r"1σ 0.06 pitch > 0.5 × the update"), (None, "no 1σ")]
)
def test_an_estimate_with_a_large_or_unknown_sigma_is_not_applied(mini_cfg, tmp_path, std, match):
    store = Store(tmp_path / "s")
    store.write(_product(mini_cfg, {"M4": Misregistration(shift_x_m=0.4)}, std_pitch=std))
    cfg, notes = effective_config(mini_cfg, store)
    assert cfg is mini_cfg and len(notes) == 1 and not notes[0].applied
    assert re.search(match, notes[0].reason)


def test_the_latest_valid_estimate_wins(mini_cfg, tmp_path):
    store = Store(tmp_path / "s")
    first = _product(mini_cfg, {"M4": Misregistration(shift_x_m=0.4)}, salt=1.0)
    second = _product(mini_cfg, {"M4": Misregistration(shift_x_m=-0.3)}, salt=2.0)
    store.write(first)
    store.write(second)
    assert latest_valid_estimate(mini_cfg, store).key == second.key
    cfg, _ = effective_config(mini_cfg, store)
    assert cfg.dms[0].misregistration.shift_x_m == pytest.approx(-0.3)


def test_as_config_round_trip():
    m = Misregistration(0.1, -0.2, math.radians(1.5), 0.02, 0.001, -0.002)
    c = as_config(m)
    assert c.rotation_deg == pytest.approx(1.5)
    assert (c.shift_x_m, c.shift_y_m, c.magnification) == (0.1, -0.2, 0.02)
    assert (c.anamorphosis_0, c.anamorphosis_45) == (0.001, -0.002)


def test_stale_products_tell_validate_it_would_test_older_products(mini_cfg, gate_store):
    """The gate's products for the configured placement are in the store; with an
    estimate applied (M4 moved) the geometry-dependent ones are not, until build runs."""
    from morfeo_calib.misregistration.apply import stale_products

    el = 90.0 - mini_cfg.atmosphere.zenith_angle_deg
    assert stale_products(mini_cfg, mini_cfg, gate_store, el) == []
    moved = mini_cfg.model_copy(
        update={
            "dms": (
                mini_cfg.dms[0].model_copy(
                    update={"misregistration": as_config(Misregistration(shift_x_m=0.4))}
                ),
                *mini_cfg.dms[1:],
            )
        }
    )
    stale = stale_products(mini_cfg, moved, gate_store, el)
    assert "command_matrix" in stale and "polc" in stale
    assert "modal_basis" not in stale and "reconstructor" not in stale


# ---------------------------------------------------------------- issue 30: per DM


def _placed(cfg):
    return {d.name: d.misregistration for d in cfg.dms}


def test_a_later_estimate_of_another_dm_keeps_the_earlier_one(mini_cfg, tmp_path):
    """M4 estimated, then a DM2-only estimate: both are applied, each from its product."""
    store = Store(tmp_path / "s")
    first = _product(mini_cfg, {"M4": Misregistration(shift_x_m=0.4)}, salt=1.0)
    second = _product(mini_cfg, {"DM2": Misregistration(shift_y_m=0.5)}, salt=2.0)
    store.write(first)
    store.write(second)
    cfg, notes = effective_config(mini_cfg, store)
    by = {n.dm: n for n in notes}
    assert by["M4"].applied and by["M4"].key == first.key
    assert by["DM2"].applied and by["DM2"].key == second.key
    assert _placed(cfg)["M4"].shift_x_m == pytest.approx(0.4)
    assert _placed(cfg)["DM2"].shift_y_m == pytest.approx(0.5)
    assert first.key[:24] in by["M4"].describe() and second.key[:24] in by["DM2"].describe()
    assert set(cfg.validation.true_dm_misregistration) == {"M4", "DM2"}


def test_a_newer_estimate_of_the_same_dm_supersedes_and_says_so(mini_cfg, tmp_path):
    store = Store(tmp_path / "s")
    old = _product(mini_cfg, {"M4": Misregistration(shift_x_m=0.4),
                              "DM2": Misregistration(shift_y_m=0.5)}, salt=1.0)  # fmt: skip
    new = _product(mini_cfg, {"M4": Misregistration(shift_x_m=-0.3)}, salt=2.0)
    store.write(old)
    store.write(new)
    cfg, notes = effective_config(mini_cfg, store)
    by = {n.dm: n for n in notes}
    assert by["M4"].key == new.key and by["M4"].superseded == (old.key,)
    assert "supersedes " + old.key[:24] in by["M4"].describe()
    assert by["DM2"].key == old.key and by["DM2"].superseded == ()
    assert _placed(cfg)["M4"].shift_x_m == pytest.approx(-0.3)
    assert _placed(cfg)["DM2"].shift_y_m == pytest.approx(0.5)


def test_a_newer_invalid_estimate_blocks_only_its_own_dm(mini_cfg, tmp_path):
    store = Store(tmp_path / "s")
    old = _product(mini_cfg, {"M4": Misregistration(shift_x_m=0.4),
                              "DM2": Misregistration(shift_y_m=0.5)}, salt=1.0)  # fmt: skip
    store.write(old)
    store.write(_product(mini_cfg, {"M4": Misregistration(shift_x_m=0.3)}, valid=False))
    cfg, notes = effective_config(mini_cfg, store)
    by = {n.dm: n for n in notes}
    assert isinstance(by["M4"], EstimateRefused) and "invalid" in by["M4"].reason
    assert by["M4"].superseded == (old.key,) and "no estimate applied for M4" in by["M4"].describe()
    assert by["DM2"].applied and _placed(cfg)["DM2"].shift_y_m == pytest.approx(0.5)
    assert _placed(cfg)["M4"] == DMMisregistration()


def test_an_unverified_estimate_is_applied_only_when_accepted(mini_cfg, tmp_path):
    store = Store(tmp_path / "s")
    why = "M4 is seen by 1 measurement pair (LGSWFS1/M4): no second pair to cross-check it"
    store.write(_product(mini_cfg, {"M4": Misregistration(shift_x_m=0.4),
                                    "DM2": Misregistration(shift_y_m=0.5)},
                         unverified={"M4": why}))  # fmt: skip
    cfg, notes = effective_config(mini_cfg, store)
    by = {n.dm: n for n in notes}
    assert not by["M4"].applied and "unverified: " + why in by["M4"].describe()
    assert "--accept-unverified" in by["M4"].describe()
    assert by["DM2"].applied  # DM2 was cross-checked
    assert _placed(cfg)["M4"] == DMMisregistration()
    cfg, notes = effective_config(mini_cfg, store, accept_unverified=True)
    assert all(n.applied for n in notes)
    assert _placed(cfg)["M4"].shift_x_m == pytest.approx(0.4)
