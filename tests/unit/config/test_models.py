"""The configuration models: both shipped files load, models are frozen and strict."""

from __future__ import annotations

import pydantic
import pytest

from morfeo_calib.config import load_config
from morfeo_calib.config.models import SystemConfig, Telescope


def test_shipped_configs_load(mini_cfg, morfeo_cfg):
    assert mini_cfg.name == "mini"
    assert morfeo_cfg.name == "morfeo"


def test_morfeo_topology(morfeo_cfg):
    kinds = [w.kind for w in morfeo_cfg.wfs]
    assert kinds.count("lgs") == 6 and kinds.count("lo") == 3 and kinds.count("ref") == 3
    assert [w.n_subap for w in morfeo_cfg.wfs if w.kind == "lgs"] == [68] * 6
    assert sorted(w.n_subap for w in morfeo_cfg.wfs if w.kind == "lo") == [1, 1, 2]
    assert [w.n_subap for w in morfeo_cfg.wfs if w.kind == "ref"] == [8] * 3
    assert len(morfeo_cfg.dms) == 3
    assert len(morfeo_cfg.atmosphere.heights_m) == 35
    modes = [ly.n_modes for ly in morfeo_cfg.reconstruction]
    assert len(modes) == 10 and modes[0] == 5000 and modes[-1] == 2000
    assert modes == sorted(modes, reverse=True)
    assert 34000 <= sum(modes) <= 36000


def test_mini_has_the_same_topology(mini_cfg):
    kinds = [w.kind for w in mini_cfg.wfs]
    assert kinds.count("lgs") == 6 and kinds.count("lo") == 3 and kinds.count("ref") == 3
    assert sorted(w.n_subap for w in mini_cfg.wfs if w.kind == "lo") == [1, 1, 2]
    assert len(mini_cfg.dms) == 3 and len(mini_cfg.reconstruction) >= 3


def test_models_are_frozen(mini_cfg):
    with pytest.raises(pydantic.ValidationError):
        mini_cfg.name = "other"  # type: ignore[misc]
    with pytest.raises(pydantic.ValidationError):
        mini_cfg.telescope.diameter_m = 1.0  # type: ignore[misc]
    # Sequences are tuples: they cannot be mutated in place either.
    assert isinstance(mini_cfg.atmosphere.heights_m, tuple)


def test_unknown_key_refused_by_model():
    with pytest.raises(pydantic.ValidationError) as exc:
        Telescope(diameter_m=8.0, colour="red")
    assert "colour" in str(exc.value)


def test_round_trip_through_json(mini_cfg):
    again = SystemConfig.model_validate(mini_cfg.model_dump(mode="json"))
    assert again == mini_cfg


def test_config_hash_is_stable_and_sensitive(mini_path, mini_cfg):
    from morfeo_calib.config import config_sha256

    assert config_sha256(load_config(mini_path)) == config_sha256(mini_cfg)
    other = mini_cfg.model_copy(update={"description": "changed"})
    assert config_sha256(other) != config_sha256(mini_cfg)
