"""Using a SPRINT estimate: the configuration the geometry-dependent products are built for.

:func:`effective_config` looks for the latest *valid* ``misregistration`` product of the
store made for this configuration's geometry (same telescope, LGS, WFS and DM fields
apart from the DM mis-registrations: :func:`~morfeo_calib.misregistration.product.
geometry_sha256`). For every DM whose estimated placement differs from the one the
configuration assumes (``dms[i].misregistration``) by more than
``misregistration.update_threshold_pitch`` (largest actuator displacement inside the
meta-pupil, in pitches; default 1/10), the estimate replaces it. Product keys hash the
configuration slices the stages read, so ``build`` then regenerates exactly the
geometry-dependent products (interaction matrices, Π_misreg, reconstructors and command
matrices downstream) and leaves the rest cached.

The simulated telescope of the validation gate keeps the placement the *file* describes:
a replaced DM not named in ``validation.true_dm_misregistration`` is added there with its
configured placement, so that the gate checks the estimate against the truth instead of
moving the truth with the estimate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from morfeo_calib.config.models import DMMisregistration, SystemConfig
from morfeo_calib.misregistration.product import PRODUCT, geometry_sha256
from morfeo_calib.optics.misregistration import Misregistration
from morfeo_calib.products.store import CatalogEntry, Store
from morfeo_calib.schedule.conditions import dm_misregistration


@dataclass(frozen=True)
class AppliedEstimate:
    """What :func:`effective_config` did for one DM."""

    dm: str
    key: str
    displacement_pitch: float
    applied: bool
    estimate: Misregistration

    def describe(self) -> str:
        verdict = "applied" if self.applied else "below threshold, not applied"
        return (
            f"{self.dm}: estimate {self.key[:24]} differs from the configured placement by "
            f"{self.displacement_pitch:.3g} pitch ({verdict})"
        )


def as_config(m: Misregistration) -> DMMisregistration:
    """A geometry Misregistration (radians) as the configuration's model (degrees)."""
    return DMMisregistration(
        shift_x_m=m.shift_x_m,
        shift_y_m=m.shift_y_m,
        rotation_deg=math.degrees(m.rotation_rad),
        magnification=m.magnification,
        anamorphosis_0=m.anamorphosis_0,
        anamorphosis_45=m.anamorphosis_45,
    )


def latest_valid_estimate(cfg: SystemConfig, store: Store) -> CatalogEntry | None:
    """The most recent valid ``misregistration`` product for ``cfg``'s geometry, if any."""
    geo = geometry_sha256(cfg)
    best = None
    for e in store.entries(PRODUCT):
        if not (store.root / e.path).is_file():
            continue
        meta = store.read(e.key, verify=False).metadata
        if not meta.get("valid") or meta.get("geometry_sha256") != geo:
            continue
        if best is None or (e.created_utc, e.key) > (best.created_utc, best.key):
            best = e
    return best


def estimate_placements(store: Store, key: str) -> dict[str, Misregistration]:
    """Per-DM placements stored in the ``misregistration`` product ``key`` (verified)."""
    p = store.read(key)
    out = {}
    for name in p.metadata.get("dms", {}):
        v = np.asarray(p.datasets[f"dms/{name}/misregistration"].data, dtype=float)
        out[name] = Misregistration(*(float(x) for x in v))
    return out


def effective_config(
    cfg: SystemConfig, store: Store | None
) -> tuple[SystemConfig, list[AppliedEstimate]]:
    """``cfg`` with the latest valid estimate applied where it exceeds the threshold."""
    from morfeo_calib.misregistration.metric import displacement_pitch

    if store is None:
        return cfg, []
    entry = latest_valid_estimate(cfg, store)
    if entry is None:
        return cfg, []
    placements = estimate_placements(store, entry.key)
    threshold = cfg.misregistration.update_threshold_pitch
    notes = []
    new_dms = []
    truth = dict(cfg.validation.true_dm_misregistration)
    for dm in cfg.dms:
        est = placements.get(dm.name)
        if est is None:
            new_dms.append(dm)
            continue
        d = displacement_pitch(cfg, dm.name, est, dm_misregistration(dm))
        apply = d > threshold
        notes.append(AppliedEstimate(dm.name, entry.key, d, apply, est))
        if apply:
            truth.setdefault(dm.name, dm.misregistration)
            new_dms.append(dm.model_copy(update={"misregistration": as_config(est)}))
        else:
            new_dms.append(dm)
    if not any(n.applied for n in notes):
        return cfg, notes
    validation = cfg.validation.model_copy(update={"true_dm_misregistration": truth})
    return cfg.model_copy(update={"dms": tuple(new_dms), "validation": validation}), notes
