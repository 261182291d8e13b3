"""A SPRINT campaign: measurements in, a ``misregistration`` product in the store out.

The orchestration behind ``morfeo-calib misreg estimate`` (the CLI only parses and
prints):

* :func:`store_bases`: the probe modes are columns of the **store's** ``modal_bases``
  product (the one ``build`` plans for this configuration; built aside when missing and
  written with the estimate), so the probes pushed, the model they are compared with and the
  products the estimate rebuilds share one basis (canonical: :mod:`morfeo_calib.modes.
  canonical`);
* :func:`measure_from_runner`: push-pull of each DM's probe modes on the runner's
  independent model with the configuration's true DM placement
  (``validation.true_dm_misregistration``);
* :func:`estimate_into_store`: the estimate (:func:`~morfeo_calib.misregistration.
  product.estimate_all`) written as a product; a refused measurement
  (:class:`~morfeo_calib.misregistration.measurement.BadMeasurement`) leaves nothing.
"""

from __future__ import annotations

import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from morfeo_calib.config.models import SystemConfig
from morfeo_calib.errors import MorfeoError
from morfeo_calib.misregistration.measurement import MeasuredInteraction
from morfeo_calib.modes.planes import ModalBasis
from morfeo_calib.products.product import Product
from morfeo_calib.products.store import Store


@dataclass(frozen=True, eq=False)
class StoreBases:
    """The modal bases of the store's ``modal_bases`` product (``key``); ``pending``: that
    product, built in memory, when the store did not hold it (written with the estimate,
    so that a refused measurement leaves nothing)."""

    bases: dict[str, ModalBasis]
    key: str
    pending: Product | None = None


def store_bases(cfg: SystemConfig, store_dir: str | Path) -> StoreBases:
    """The ``modal_bases`` product ``build`` plans for ``cfg``: read from the store at
    ``store_dir`` when it holds it, else built aside (:class:`StoreBases`)."""
    from morfeo_calib.modes.stage import bases_from_product
    from morfeo_calib.pipeline.build import plan, run_plan
    from morfeo_calib.pipeline.executors import make_executor
    from morfeo_calib.pipeline.registry import default_graph

    root = Path(store_dir)
    store = Store(root) if root.is_dir() else None
    probe = store if store is not None else _NoStore()
    (item,) = [i for i in plan(cfg, default_graph(), probe, ["modal_bases"])]
    if store is not None and store.has(item.key):
        return StoreBases(bases_from_product(store.read(item.key)), item.key)
    with tempfile.TemporaryDirectory(prefix="modal_bases.") as tmp:
        aside = Store(Path(tmp) / "store")
        executor = make_executor(serial=True)
        try:
            run_plan(cfg, [item], aside, executor)
        finally:
            executor.close()
        product = aside.read(item.key)
    return StoreBases(bases_from_product(product), item.key, product)


class _NoStore:
    def has(self, key: str) -> bool:
        return False


def measure_from_runner(
    cfg: SystemConfig,
    zenith_angle_deg: float,
    *,
    seed: int,
    noise: bool,
    repeats: int,
    amplitude_m: float,
    wfs_names: Sequence[str] | None = None,
    dm_names: Sequence[str] | None = None,
    bases: Mapping[str, ModalBasis] | None = None,
) -> list[MeasuredInteraction]:
    """Push-pull of each DM's probe modes on the runner's independent model, with the
    configuration's true DM placement (``validation.true_dm_misregistration``).
    ``bases`` (per DM; default computed from the configuration) give the probe shapes."""
    from morfeo_calib.misregistration.probes import probe_m2c, probe_modes
    from morfeo_calib.modes.planes import modal_basis, plane_models
    from morfeo_calib.runner.calibration import push_pull
    from morfeo_calib.runner.gate import true_dm_misregistration
    from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions

    lgs = [w.name for w in cfg.wfs if w.kind == "lgs"]
    wfs_names = list(wfs_names or lgs)
    dms = {d.name: d for d in cfg.dms}
    dm_names = list(dm_names or dms)
    for n in wfs_names:
        if n not in lgs:
            raise MorfeoError(f"--wfs {n!r}: not an LGS WFS of the configuration; LGS WFS: {lgs}")
    for n in dm_names:
        if n not in dms:
            raise MorfeoError(f"--dm {n!r}: no such DM; DMs: {sorted(dms)}")
    opt = RunnerOptions(
        noise=noise, duration_s=0.01, dm_misregistration=true_dm_misregistration(cfg)
    )
    pm = PhysicalModel(cfg, zenith_angle_deg=zenith_angle_deg, seed=seed, options=opt)
    planes = plane_models(cfg)
    bases = dict(bases or {})
    out = []
    for d in dm_names:
        basis = bases.get(d) or modal_basis(cfg, planes[d])
        modes = probe_modes(cfg, d)
        shapes = probe_m2c(cfg, d, basis, modes)
        for w in wfs_names:
            matrix, rms = push_pull(
                pm, w, d, shapes, amplitude_m=amplitude_m, repeats=repeats, noise=noise
            )
            out.append(
                MeasuredInteraction(
                    w,
                    d,
                    tuple(modes),
                    matrix,
                    zenith_angle_deg,
                    rms if noise else 0.0,  # noise off: exactly noise-free (a statement)
                    source=f"runner push-pull (seed {seed}, noise {'on' if noise else 'off'})",
                )
            )
    return out


def estimate_into_store(
    cfg: SystemConfig,
    store_dir: str | Path,
    measurements: Sequence[MeasuredInteraction],
    *,
    source: str,
    bases: StoreBases | None = None,
):
    """Estimate from ``measurements`` and write the ``misregistration`` product (valid or
    not) — with the ``modal_bases`` product it used, when the store lacked it — into the
    store at ``store_dir``; returns ``(outcome, product)``. ``bases`` default to
    :func:`store_bases`. Raises ``BadMeasurement`` (nothing written, no store created)
    for a refused measurement."""
    from morfeo_calib.misregistration.product import estimate_all, to_product

    sb = store_bases(cfg, store_dir) if bases is None else bases
    outcome = estimate_all(cfg, measurements, bases=sb.bases)
    product: Product = to_product(cfg, outcome, measurements, source=source, bases_key=sb.key)
    store = Store(store_dir)  # only now: a refused measurement leaves nothing
    if sb.pending is not None and not store.has(sb.key):
        store.write(sb.pending)
    store.write(product)
    return outcome, product
