"""Using SPRINT estimates: the configuration the geometry-dependent products are built for.

:func:`effective_config` reads the ``misregistration`` products of the store made for
this configuration's geometry (same telescope, LGS, WFS and DM fields apart from the DM
mis-registrations: :func:`~morfeo_calib.misregistration.product.geometry_sha256`) and
decides **per DM**, newest product first: the newest product that estimated a DM (named
in its pairs or its placements) decides for that DM; older products' estimates of it are
*superseded* (listed in the note). A DM that the newest products did not measure keeps
the newest estimate that did — a DM2-only estimate does not undo M4's earlier one.

The deciding estimate of a DM is applied only when

* the product is valid (every verdict of :mod:`~morfeo_calib.misregistration.verdict`
  and the cross-pair consistency passed) — an older valid estimate is never used in
  place of a newer invalid one of the same DM (the newer measurement says the older one
  may be stale);
* the DM's 1σ displacement (``dms.<dm>.std_pitch``) is at most
  ``misregistration.max_std_fraction × update_threshold_pitch``;
* the DM's estimate is **verified** (``dms.<dm>.unverified`` empty: a single
  measurement pair cannot be cross-checked, a measurement without a noise statement
  cannot be χ²-tested) — or the user accepts unverified estimates explicitly
  (``accept_unverified``; ``build --accept-unverified``);

otherwise an :class:`EstimateRefused` for that DM says why and the DM keeps its
configured placement. A DM whose estimated placement differs from the one the
configuration assumes (``dms[i].misregistration``) by more than
``misregistration.update_threshold_pitch`` (largest actuator displacement inside the
meta-pupil, in pitches; default 1/10) gets the estimate. Product keys hash the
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


def _superseded(keys: tuple[str, ...]) -> str:
    return f"; supersedes {', '.join(k[:24] for k in keys)}" if keys else ""


@dataclass(frozen=True)
class AppliedEstimate:
    """What :func:`effective_config` did for one DM: the estimate of product ``key``
    (``superseded``: the older products' estimates of this DM it replaces)."""

    dm: str
    key: str
    displacement_pitch: float
    applied: bool
    estimate: Misregistration
    superseded: tuple[str, ...] = ()

    def describe(self) -> str:
        verdict = "applied" if self.applied else "below threshold, not applied"
        return (
            f"{self.dm}: estimate {self.key[:24]} differs from the configured placement by "
            f"{self.displacement_pitch:.3g} pitch ({verdict}){_superseded(self.superseded)}"
        )


@dataclass(frozen=True)
class EstimateRefused:
    """The deciding estimate of ``dm`` (product ``key``) is not applied (``reason``): the DM
    keeps its configured placement; ``dm`` empty: the whole product."""

    key: str
    reason: str
    applied: bool = False
    dm: str = ""
    superseded: tuple[str, ...] = ()

    def describe(self) -> str:
        who = f"{self.dm}: " if self.dm else ""
        tail = f"no estimate applied for {self.dm}" if self.dm else "no estimate applied"
        return (
            f"{who}estimate {self.key[:24]} not applied: {self.reason}; {tail}"
            f"{_superseded(self.superseded)}"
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


def _estimates(cfg: SystemConfig, store: Store) -> list[tuple[CatalogEntry, dict]]:
    """``misregistration`` products for ``cfg``'s geometry, newest first, with metadata."""
    geo = geometry_sha256(cfg)
    out = []
    for e in store.entries(PRODUCT):
        if not (store.root / e.path).is_file():
            continue
        meta = store.read(e.key, verify=False).metadata
        if meta.get("geometry_sha256") == geo:
            out.append((e, meta))
    out.sort(key=lambda x: (x[0].created_utc, x[0].key), reverse=True)
    return out


def latest_estimate(cfg: SystemConfig, store: Store) -> tuple[CatalogEntry, dict] | None:
    """The newest ``misregistration`` product for ``cfg``'s geometry (valid or not)."""
    found = _estimates(cfg, store)
    return found[0] if found else None


def latest_valid_estimate(cfg: SystemConfig, store: Store) -> CatalogEntry | None:
    """The most recent valid ``misregistration`` product for ``cfg``'s geometry, if any
    (for the record: :func:`effective_config` decides per DM)."""
    for e, meta in _estimates(cfg, store):
        if meta.get("valid"):
            return e
    return None


def covered_dms(meta: dict) -> set[str]:
    """The DMs a ``misregistration`` product estimated (its pairs' and placements' DMs)."""
    dms = set(meta.get("dms") or {})
    dms |= {k.split("/", 1)[1] for k in (meta.get("pairs") or {}) if "/" in k}
    return dms


def refusal(
    cfg: SystemConfig, meta: dict, dm: str | None = None, accept_unverified: bool = False
) -> str | None:
    """Why an estimate (its product metadata) may not be applied — to ``dm``, or to any
    of its DMs when ``dm`` is None — or ``None``."""
    if not meta.get("valid"):
        return "invalid: " + ("; ".join(meta.get("reasons") or []) or "no reason recorded")
    limit = cfg.misregistration.max_std_fraction * cfg.misregistration.update_threshold_pitch
    placed = meta.get("dms") or {}
    for name in [dm] if dm is not None else list(placed):
        m = placed.get(name)
        if m is None:
            return f"{name}: no placement recorded"
        std = m.get("std_pitch")
        if std is None:
            return f"{name}: no 1σ recorded (an estimate made before the verdict checks)"
        if not std <= limit:
            return (
                f"{name}: 1σ {std:.3g} pitch > {cfg.misregistration.max_std_fraction:g} × the "
                f"update threshold {cfg.misregistration.update_threshold_pitch:g} pitch"
            )
        if m.get("unverified") and not accept_unverified:
            return (
                f"unverified: {m['unverified']} (apply it with build --accept-unverified "
                "after checking it)"
            )
    return None


def estimate_placements(store: Store, key: str) -> dict[str, Misregistration]:
    """Per-DM placements stored in the ``misregistration`` product ``key`` (verified)."""
    p = store.read(key)
    out = {}
    for name in p.metadata.get("dms", {}):
        v = np.asarray(p.datasets[f"dms/{name}/misregistration"].data, dtype=float)
        out[name] = Misregistration(*(float(x) for x in v))
    return out


def deciding_estimates(
    cfg: SystemConfig, store: Store
) -> dict[str, tuple[CatalogEntry, dict, tuple[str, ...]]]:
    """Per configured DM: the newest product that estimated it, its metadata and the keys
    of the older products it supersedes (module docstring)."""
    names = {d.name for d in cfg.dms}
    out: dict[str, tuple[CatalogEntry, dict, tuple[str, ...]]] = {}
    for entry, meta in _estimates(cfg, store):
        for dm in sorted(covered_dms(meta) & names):
            if dm in out:
                e, m, older = out[dm]
                out[dm] = (e, m, (*older, entry.key))
            else:
                out[dm] = (entry, meta, ())
    return out


def effective_config(
    cfg: SystemConfig, store: Store | None, *, accept_unverified: bool = False
) -> tuple[SystemConfig, list[AppliedEstimate | EstimateRefused]]:
    """``cfg`` with each DM's deciding estimate applied where it may be and exceeds the
    threshold (module docstring); the notes say, per DM, what was done and why."""
    from morfeo_calib.misregistration.metric import displacement_pitch

    if store is None:
        return cfg, []
    decided = deciding_estimates(cfg, store)
    threshold = cfg.misregistration.update_threshold_pitch
    notes: list[AppliedEstimate | EstimateRefused] = []
    placements: dict[str, dict[str, Misregistration]] = {}
    new_dms = []
    truth = dict(cfg.validation.true_dm_misregistration)
    for dm in cfg.dms:
        if dm.name not in decided:
            new_dms.append(dm)
            continue
        entry, meta, older = decided[dm.name]
        why = refusal(cfg, meta, dm.name, accept_unverified)
        if why is not None:
            notes.append(EstimateRefused(entry.key, why, dm=dm.name, superseded=older))
            new_dms.append(dm)
            continue
        if entry.key not in placements:
            placements[entry.key] = estimate_placements(store, entry.key)
        est = placements[entry.key][dm.name]
        d = displacement_pitch(cfg, dm.name, est, dm_misregistration(dm))
        apply = d > threshold
        notes.append(AppliedEstimate(dm.name, entry.key, d, apply, est, older))
        if apply:
            truth.setdefault(dm.name, dm.misregistration)
            new_dms.append(dm.model_copy(update={"misregistration": as_config(est)}))
        else:
            new_dms.append(dm)
    if not any(n.applied for n in notes):
        return cfg, notes
    validation = cfg.validation.model_copy(update={"true_dm_misregistration": truth})
    return cfg.model_copy(update={"dms": tuple(new_dms), "validation": validation}), notes


def stale_products(
    configured: SystemConfig, effective: SystemConfig, store: Store, elevation_deg: float
) -> list[str]:
    """Products the validation gate would run for ``effective`` (the configuration with
    an estimate applied) that ``store`` lacks while it holds those of ``configured``:
    ``build`` has not been run since the estimate, and the gate would test the older
    products (found by their conditions alone)."""
    from morfeo_calib.runner.loop import planned_keys

    eff = planned_keys(effective, store, float(elevation_deg))
    old = planned_keys(configured, store, float(elevation_deg))
    return sorted(
        {
            product
            for (product, cond), key in eff.items()
            if not store.has(key) and store.has(old.get((product, cond), ""))
        }
    )
