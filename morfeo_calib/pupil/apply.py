"""Using a pupil estimate: the WFS pupil registrations the products are built for.

:func:`effective_config` takes the **newest** ``pupil_registration`` product of the
store made for this configuration's geometry (:func:`~morfeo_calib.pupil.product.
geometry_sha256`: telescope and WFS fields without their registrations). Each WFS of it
whose estimate is valid (its own verdict) replaces ``wfs[i].pupil_registration`` when its
pupil-edge image differs from the configured one by more than
``pupil.update_threshold_subap`` subapertures; an invalid WFS is not applied (and said
so) — an older product is never used in its place. The keys of the stages that read the
WFS fields change with the registration, so ``build`` then rebuilds exactly the products
that depend on it (valid subapertures, interaction matrices and everything downstream).

The validation gate's truth keeps the registration the *file* describes: a replaced WFS
not named in ``validation.true_wfs_pupil`` is added there with its configured
registration, so that the gate checks the estimate against the truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from morfeo_calib.config.models import PupilRegistration, SystemConfig
from morfeo_calib.products.store import CatalogEntry, Store
from morfeo_calib.pupil.product import PRODUCT, edge_displacement_subap, geometry_sha256
from morfeo_calib.sensors.lenslets import PupilImage


@dataclass(frozen=True)
class AppliedPupil:
    """What :func:`effective_config` did for one WFS."""

    wfs: str
    key: str
    displacement_subap: float
    applied: bool
    estimate: PupilImage | None
    reason: str | None = None

    def describe(self) -> str:
        if self.reason is not None:
            return f"{self.wfs}: estimate {self.key[:28]} not applied: {self.reason}"
        what = "applied" if self.applied else "below threshold, not applied"
        return (
            f"{self.wfs}: pupil estimate {self.key[:28]} moves the pupil edge by "
            f"{self.displacement_subap:.3g} subaperture ({what})"
        )


def as_config(img: PupilImage) -> PupilRegistration:
    return PupilRegistration(
        shift_x_subap=img.shift_x,
        shift_y_subap=img.shift_y,
        magnification=img.magnification,
        anamorphosis_0=img.anamorphosis_0,
        anamorphosis_45=img.anamorphosis_45,
    )


def configured_image(reg: PupilRegistration) -> PupilImage:
    return PupilImage(
        reg.shift_x_subap,
        reg.shift_y_subap,
        reg.magnification,
        reg.anamorphosis_0,
        reg.anamorphosis_45,
    )


def latest_estimate(cfg: SystemConfig, store: Store) -> tuple[CatalogEntry, dict] | None:
    """The newest ``pupil_registration`` product for ``cfg``'s geometry (valid or not)."""
    geo = geometry_sha256(cfg)
    found = []
    for e in store.entries(PRODUCT):
        if not (store.root / e.path).is_file():
            continue
        meta = store.read(e.key, verify=False).metadata
        if meta.get("geometry_sha256") == geo:
            found.append((e, meta))
    found.sort(key=lambda x: (x[0].created_utc, x[0].key), reverse=True)
    return found[0] if found else None


def effective_config(
    cfg: SystemConfig, store: Store | None
) -> tuple[SystemConfig, list[AppliedPupil]]:
    """``cfg`` with the newest pupil estimate applied where valid and above threshold."""
    if store is None:
        return cfg, []
    found = latest_estimate(cfg, store)
    if found is None:
        return cfg, []
    entry, meta = found
    product = store.read(entry.key)  # verified: checksums
    notes: list[AppliedPupil] = []
    truth = dict(cfg.validation.true_wfs_pupil)
    new_wfs = []
    for w in cfg.wfs:
        m = (meta.get("wfs") or {}).get(w.name)
        if m is None:
            new_wfs.append(w)
            continue
        if not m.get("valid"):
            notes.append(
                AppliedPupil(w.name, entry.key, 0.0, False, None, m.get("reason") or "invalid")
            )
            new_wfs.append(w)
            continue
        vals = np.asarray(product.datasets[f"wfs/{w.name}/registration"].data, dtype=float)
        est = PupilImage(*(float(x) for x in vals))
        d = edge_displacement_subap(est, configured_image(w.pupil_registration), 0.5 * w.n_subap)
        apply = d > cfg.pupil.update_threshold_subap
        notes.append(AppliedPupil(w.name, entry.key, d, apply, est))
        if apply:
            truth.setdefault(w.name, w.pupil_registration)
            new_wfs.append(w.model_copy(update={"pupil_registration": as_config(est)}))
        else:
            new_wfs.append(w)
    if not any(n.applied for n in notes):
        return cfg, notes
    validation = cfg.validation.model_copy(update={"true_wfs_pupil": truth})
    return cfg.model_copy(update={"wfs": tuple(new_wfs), "validation": validation}), notes
