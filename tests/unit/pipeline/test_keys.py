"""Config slices of stage keys: dotted paths, ``*`` over lists, what a DM placement touches."""

from __future__ import annotations

import pytest

from morfeo_calib.config.models import DMMisregistration
from morfeo_calib.pipeline.build import elevation_nodes, plan
from morfeo_calib.pipeline.keys import config_slice
from morfeo_calib.pipeline.registry import default_graph


class _Empty:
    def has(self, key: str) -> bool:
        return False


def test_star_maps_over_list_elements(mini_cfg):
    s = config_slice(mini_cfg, ["dms.*.pitch_m", "telescope.diameter_m"])
    assert s == {"dms.*.pitch_m": [0.8, 1.6, 2.4], "telescope.diameter_m": 8.0}
    with pytest.raises(KeyError, match="not a list"):
        config_slice(mini_cfg, ["telescope.*.x"])
    with pytest.raises(KeyError, match="no field"):
        config_slice(mini_cfg, ["dms.*.nope"])


def test_a_dm_placement_change_rebuilds_the_dm_geometry_and_keeps_the_rest(mini_cfg):
    """Only D_DM, Π, Mc, H (and the degraded Mc, H) depend on where the DMs really are."""
    dms = list(mini_cfg.dms)
    dms[0] = dms[0].model_copy(update={"misregistration": DMMisregistration(shift_x_m=0.4)})
    moved = mini_cfg.model_copy(update={"dms": tuple(dms)})
    keys = [
        {
            it.stage.name: it.key
            for it in plan(c, default_graph(), _Empty(), None, elevation_nodes(c))
        }  # fmt: skip
        for c in (mini_cfg, moved)
    ]
    same = {n for n in keys[0] if keys[0][n] == keys[1][n]}
    kept = {"modal_bases", "projection", "temporal_filters", "layer_interaction", "ttf_filter"}
    kept |= {"reconstructor", "lo_reconstructor", "multirate_lut"}
    kept |= {"slope_space_matrix"}  # the degraded updates' B̂ = G N⁻¹ Gᵀ: layers only
    assert same == kept | {"ref_reconstructor", "ncpa_lut", "ref_gain_lut"}
    assert {"interaction", "virtual_to_physical", "command_matrix", "polc"}.isdisjoint(same)
    assert "degraded_command_matrix" not in same
