"""The memoised LO → DM combiner equals the direct computation, whatever the field
rotation (it depends on the telescope and DMs only), and hands out copies."""

from __future__ import annotations

import numpy as np

from morfeo_calib.schedule import ngs_cache
from morfeo_calib.schedule.conditions import ngs_frame
from morfeo_calib.tomography.low_order import lo_to_dm_commands


def test_combiner_is_independent_of_the_field_rotation_and_memoised(mini_cfg):
    direct = lo_to_dm_commands(mini_cfg)
    turned = lo_to_dm_commands(ngs_frame(mini_cfg, {"field_rotation_deg": 17.0}))
    for name, c in direct.items():
        np.testing.assert_array_equal(c, turned[name])
    a = ngs_cache.lo_combiner(mini_cfg)
    b = ngs_cache.lo_combiner(ngs_frame(mini_cfg, {"field_rotation_deg": 3.0}))
    for name, c in direct.items():
        np.testing.assert_array_equal(a[name], c)
        np.testing.assert_array_equal(b[name], c)
    a["M4"][:] = 0.0  # a caller's copy: the cache is untouched
    np.testing.assert_array_equal(ngs_cache.lo_combiner(mini_cfg)["M4"], direct["M4"])
    dms = list(mini_cfg.dms)
    dms[0] = dms[0].model_copy(update={"pitch_m": 0.7})
    other = mini_cfg.model_copy(update={"dms": tuple(dms)})
    assert ngs_cache._key(other) != ngs_cache._key(mini_cfg)
