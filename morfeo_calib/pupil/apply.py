"""Using pupil estimates: the WFS pupil registrations the products are built for.

:func:`effective_config` reads the ``pupil_registration`` products of the store made for
this configuration's geometry (:func:`~morfeo_calib.pupil.product.geometry_sha256`:
telescope and WFS fields without their registrations) and decides **per WFS**, newest
product first: the newest product holding a WFS's map decides for it, older products'
estimates of that WFS are superseded (said in the note), and a WFS the newest products
did not measure keeps the newest estimate that did. The deciding estimate replaces
``wfs[i].pupil_registration`` when it is valid (its own verdict), **verified** (no
alternative reading of the map — rotated 180°, or another WFS's lenslet geometry — fits
it as well with a different registration: :func:`~morfeo_calib.pupil.product.ambiguity`;
or ``accept_unverified``, ``build --accept-unverified``) and its pupil-edge image differs
from the configured one by more than ``pupil.update_threshold_subap`` subapertures; an
invalid or unverified WFS is not applied (and said so) — an older estimate is never used
in its place. The keys of the stages that read the WFS fields change with the
registration, so ``build`` then rebuilds exactly the products that depend on it (valid
subapertures, interaction matrices and everything downstream).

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
    """What :func:`effective_config` did for one WFS (``superseded``: the older products'
    estimates of this WFS that the deciding one, ``key``, replaces)."""

    wfs: str
    key: str
    displacement_subap: float
    applied: bool
    estimate: PupilImage | None
    reason: str | None = None
    superseded: tuple[str, ...] = ()

    def describe(self) -> str:
        older = (
            f"; supersedes {', '.join(k[:28] for k in self.superseded)}" if self.superseded else ""
        )
        if self.reason is not None:
            return f"{self.wfs}: estimate {self.key[:28]} not applied: {self.reason}{older}"
        what = "applied" if self.applied else "below threshold, not applied"
        return (
            f"{self.wfs}: pupil estimate {self.key[:28]} moves the pupil edge by "
            f"{self.displacement_subap:.3g} subaperture ({what}){older}"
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


def _estimates(cfg: SystemConfig, store: Store) -> list[tuple[CatalogEntry, dict]]:
    """``pupil_registration`` products for ``cfg``'s geometry, newest first, with metadata."""
    geo = geometry_sha256(cfg)
    found = []
    for e in store.entries(PRODUCT):
        if not (store.root / e.path).is_file():
            continue
        meta = store.read(e.key, verify=False).metadata
        if meta.get("geometry_sha256") == geo:
            found.append((e, meta))
    found.sort(key=lambda x: (x[0].created_utc, x[0].key), reverse=True)
    return found


def latest_estimate(cfg: SystemConfig, store: Store) -> tuple[CatalogEntry, dict] | None:
    """The newest ``pupil_registration`` product for ``cfg``'s geometry (valid or not)."""
    found = _estimates(cfg, store)
    return found[0] if found else None


def deciding_estimates(
    cfg: SystemConfig, store: Store
) -> dict[str, tuple[CatalogEntry, dict, tuple[str, ...]]]:
    """Per configured WFS: the newest product holding its map, that product's metadata
    for it, and the keys of the older products it supersedes."""
    names = {w.name for w in cfg.wfs}
    out: dict[str, tuple[CatalogEntry, dict, tuple[str, ...]]] = {}
    for entry, meta in _estimates(cfg, store):
        for name, m in (meta.get("wfs") or {}).items():
            if name not in names:
                continue
            if name in out:
                e, mm, older = out[name]
                out[name] = (e, mm, (*older, entry.key))
            else:
                out[name] = (entry, m, ())
    return out


def effective_config(
    cfg: SystemConfig, store: Store | None, *, accept_unverified: bool = False
) -> tuple[SystemConfig, list[AppliedPupil]]:
    """``cfg`` with each WFS's deciding pupil estimate applied where it is valid, verified
    (or ``accept_unverified``) and above the threshold (module docstring)."""
    if store is None:
        return cfg, []
    decided = deciding_estimates(cfg, store)
    products = {}
    notes: list[AppliedPupil] = []
    truth = dict(cfg.validation.true_wfs_pupil)
    new_wfs = []
    for w in cfg.wfs:
        if w.name not in decided:
            new_wfs.append(w)
            continue
        entry, m, older = decided[w.name]
        why = None
        if not m.get("valid"):
            why = m.get("reason") or "invalid"
        elif m.get("unverified") and not accept_unverified:
            why = (
                f"unverified: {m['unverified']} (apply it with build --accept-unverified "
                "after checking it)"
            )
        if why is not None:
            notes.append(AppliedPupil(w.name, entry.key, 0.0, False, None, why, older))
            new_wfs.append(w)
            continue
        if entry.key not in products:
            products[entry.key] = store.read(entry.key)  # verified: checksums
        data = products[entry.key].datasets[f"wfs/{w.name}/registration"].data
        est = PupilImage(*(float(x) for x in np.asarray(data, dtype=float)))
        d = edge_displacement_subap(est, configured_image(w.pupil_registration), 0.5 * w.n_subap)
        apply = d > cfg.pupil.update_threshold_subap
        notes.append(AppliedPupil(w.name, entry.key, d, apply, est, superseded=older))
        if apply:
            truth.setdefault(w.name, w.pupil_registration)
            new_wfs.append(w.model_copy(update={"pupil_registration": as_config(est)}))
        else:
            new_wfs.append(w)
    if not any(n.applied for n in notes):
        return cfg, notes
    validation = cfg.validation.model_copy(update={"true_wfs_pupil": truth})
    return cfg.model_copy(update={"wfs": tuple(new_wfs), "validation": validation}), notes
