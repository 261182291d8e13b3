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
from pydantic import BaseModel

from morfeo_calib.config.models import DeformableMirror, SystemConfig
from morfeo_calib.products.canonical import canonical_json

#: What the combiner reads (:func:`~morfeo_calib.tomography.low_order.lo_to_dm_commands`):
#: the telescope and the DM geometry (every DM field but its mis-registration).
COMBINER_DM_FIELDS = tuple(f for f in DeformableMirror.model_fields if f != "misregistration")
_MAX = 4
_cache: OrderedDict[str, dict[str, np.ndarray]] = OrderedDict()


def _json(value):
    return value.model_dump(mode="json") if isinstance(value, BaseModel) else value


def _key(cfg: SystemConfig) -> str:
    """Content hash of the fields the combiner reads, read field by field: ``cfg`` may be a
    stage's restricted view (:class:`~morfeo_calib.pipeline.view.ConfigView`), which
    exposes the declared fields only (no ``model_dump`` of the whole configuration)."""
    doc = {
        "telescope": cfg.telescope.model_dump(mode="json"),
        "dms": [{f: _json(getattr(d, f)) for f in COMBINER_DM_FIELDS} for d in cfg.dms],
    }
    return hashlib.sha256(canonical_json(doc).encode()).hexdigest()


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
