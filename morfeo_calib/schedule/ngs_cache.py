"""The LO → DM combiner of an LO node, computed once per DM geometry.

``lo_reconstructor`` stores the combiner ``C[dm_command, lo_mode]``
(:func:`~morfeo_calib.tomography.low_order.lo_to_dm_commands`) beside the reconstructor.
It depends on the telescope and the DMs only — not on the NGS asterism nor on the field
rotation — and costs a minute at full scale, while the reconstructor of a new
field-rotation node costs milliseconds. This memo keeps the last few combiners by the
content of the fields they are built from, so that a process rebuilding LO nodes (``schedule
build --with-ngs``, the bench) computes the combiner once. Results are copies: the cached
arrays are never handed out.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict

import numpy as np

from morfeo_calib.config.models import SystemConfig
from morfeo_calib.modes.stage import DM_GEOMETRY_READS
from morfeo_calib.pipeline.keys import config_slice
from morfeo_calib.products.canonical import canonical_json

#: What the combiner reads (:func:`~morfeo_calib.tomography.low_order.lo_to_dm_commands`):
#: the telescope and the DM geometry (not the mis-registration).
COMBINER_READS = ("telescope", *DM_GEOMETRY_READS)
_MAX = 4
_cache: OrderedDict[str, dict[str, np.ndarray]] = OrderedDict()


def _key(cfg: SystemConfig) -> str:
    return hashlib.sha256(canonical_json(config_slice(cfg, COMBINER_READS)).encode()).hexdigest()


def lo_combiner(cfg: SystemConfig) -> dict[str, np.ndarray]:
    """``lo_to_dm_commands(cfg)``, memoised on the telescope and DM fields."""
    from morfeo_calib.tomography.low_order import lo_to_dm_commands

    k = _key(cfg)
    if k not in _cache:
        _cache[k] = {name: np.array(c, copy=True) for name, c in lo_to_dm_commands(cfg).items()}
        while len(_cache) > _MAX:
            _cache.popitem(last=False)
    _cache.move_to_end(k)
    return {name: c.copy() for name, c in _cache[k].items()}
