"""Stages of the NCPA chain: ``ncpa_lut`` (the LGS-path LUT from the calibrated model) and
``ref_gain_lut`` (the Ref integrator gain per R magnitude and frame rate).

``ncpa_lut``: one product for every condition (the table spans them): the model of
``ncpa.lgs_terms`` (:mod:`morfeo_calib.ncpa.model`) on the nodes of the axes, or the
measured table ``ncpa.lgs_table_path`` (:mod:`morfeo_calib.ncpa.measured`), its modal
images on the pupil DM's modes (``modal_bases``), its slope images per LGS WFS, the
interpolation-error estimate; version 1, the root of its lineage
(:mod:`morfeo_calib.ncpa.lut`).

``ref_gain_lut``: :func:`morfeo_calib.ncpa.gain.gain_table` on the nodes of
``ncpa.ref_gain`` with the Ref loop's delay and the modal noise of the
``ref_reconstructor``.
"""

from __future__ import annotations

import numpy as np

from morfeo_calib.modes.stage import DM_GEOMETRY_READS, bases_from_product
from morfeo_calib.ncpa.axes import LUTAxes
from morfeo_calib.ncpa.lut import NCPALut
from morfeo_calib.ncpa.measured import read_lgs_table
from morfeo_calib.ncpa.model import basis_noll, lgs_table, modal_images, zernike_slopes
from morfeo_calib.pipeline.stage import Estimate, Stage, StageContext, StageResult
from morfeo_calib.products.product import Dataset
from morfeo_calib.products.registry import DatasetSpec, GateCoverage, ProductType

LUT_READS = (
    "telescope",
    "wfs",
    "lgs.sodium_altitude_m",
    *DM_GEOMETRY_READS,
    "ncpa.elevation_nodes_deg",
    "ncpa.derotation_step_deg",
    "ncpa.sodium_altitude_nodes_m",
    "ncpa.elevation_margin_deg",
    "ncpa.sodium_margin_m",
    "ncpa.basis_max_noll",
    "ncpa.lgs_terms",
    "ncpa.lgs_table_path",
    "ncpa.lgs_table_sha256",
)


def build_lut(cfg, m2c: dict[str, np.ndarray]) -> NCPALut:
    """The model LUT of ``cfg`` (module docstring); ``m2c``: every DM's M2C by name."""
    ncpa = cfg.ncpa
    basis = basis_noll(ncpa)
    if ncpa.lgs_table_path is not None:
        axes, table = read_lgs_table(ncpa, basis)
    else:
        axes = LUTAxes.from_config(ncpa)
        table = lgs_table(ncpa, basis, axes, cfg.lgs.sodium_altitude_m)
    lgs = [w.name for w in cfg.wfs if w.kind == "lgs"]
    return NCPALut(
        axes=axes,
        basis_noll=basis,
        coefficients=table,
        modal_images=modal_images(cfg, basis, m2c),
        slope_images={n: zernike_slopes(cfg, n, basis) for n in lgs},
        dm_modes={d.name: int(m2c[d.name].shape[1]) for d in cfg.dms},
    )


def _lut(ctx: StageContext) -> StageResult:
    bases = bases_from_product(ctx.inputs["modal_bases"])
    lut = build_lut(ctx.cfg, {d.name: bases[d.name].m2c for d in ctx.cfg.dms})
    err = lut.interpolation_error
    return StageResult(
        lut.to_datasets(),
        {
            **lut.metadata(),
            "source": "model" if ctx.cfg.ncpa.lgs_table_path is None else "measured_table",
            "parent_key": None,
            "max_interpolation_error_nm": float(np.max(err) / 1e-9),
            "max_rms_nm": float(np.max(np.linalg.norm(lut.coefficients, axis=-1)) / 1e-9),
        },
    )


def _lut_estimate(cfg) -> Estimate:
    """The table (coefficients and modal offsets per cell) and the pupil-DM fit of
    :func:`~morfeo_calib.ncpa.model.modal_images`: its actuator overlaps, normal matrix
    and eigenvectors, the Zernike samples of the pupil and the sparse influence samples
    (about 50 actuators per pupil sample)."""
    from morfeo_calib.modes.planes import plane_models
    from morfeo_calib.ncpa.model import basis_noll, pupil_dm

    n_nodes = len(cfg.ncpa.elevation_nodes_deg) * len(cfg.ncpa.sodium_altitude_nodes_m)
    n_nodes *= round(360.0 / cfg.ncpa.derotation_step_deg)
    n_modes = sum(d.n_modes for d in cfg.dms)
    dm = pupil_dm(cfg)
    n_act = plane_models(cfg)[dm.name].n_actuators
    n_pix = cfg.telescope.pupil_samples**2
    k = len(basis_noll(cfg.ncpa))
    fit = 8.0 * (n_act * n_act + 3 * dm.n_modes**2 + 2 * n_pix * k) + 12.0 * 50 * n_pix
    flops = 2.0 * n_nodes * n_modes * 64 + 2.0 * dm.n_modes * n_act * (n_act + dm.n_modes)
    flops += 9.0 * dm.n_modes**3
    return Estimate(memory_bytes=8.0 * n_nodes * n_modes * 2 + fit, flops=flops)


_CELL = ("elevation", "derotation", "sodium_altitude")

#: Written by this stage (version 1) and by ``ncpa update`` (version n + 1,
#: :func:`morfeo_calib.ncpa.lut.updated_product`): one layout.
NCPA_LUT = ProductType(
    "ncpa_lut",
    1,
    "LGS-path NCPA look-up table over elevation x derotation x sodium altitude: Zernike "
    "coefficients [m], HO modal offsets [m] and modal/slope images, interpolation-error "
    "bound [m], observation counts; versioned (inputs.parent) by telemetry updates.",
    datasets=(
        DatasetSpec("axes/elevation_deg", "deg", ("elevation",), "elevation nodes"),
        DatasetSpec("axes/derotation_deg", "deg", ("derotation",), "derotation nodes (periodic)"),
        DatasetSpec("axes/sodium_altitude_m", "m", ("sodium_altitude",), "sodium altitude nodes"),
        DatasetSpec("basis_noll", "1", ("mode",), "Noll index of each Zernike basis mode"),
        DatasetSpec("coefficients", "m", (*_CELL, "mode"), "Zernike coefficients, m RMS"),
        DatasetSpec("modal_images", "m/m", ("dm_mode", "mode"), "Zernike -> HO DM modes"),
        DatasetSpec("modal_offsets", "m", (*_CELL, "dm_mode"), "HO modal offsets r"),
        DatasetSpec("interpolation_error", "m", _CELL, "linear-interpolation error bound"),
        DatasetSpec("counts", "1", _CELL, "telemetry observations fitted per cell"),
        DatasetSpec("slope_images/*", "rad/m", ("slope", "mode"), "Zernike -> LGS WFS slopes"),
    ),
)

STAGE_LUT = Stage(
    name="ncpa_lut",
    product_type=NCPA_LUT,
    compute=_lut,
    reads=LUT_READS,
    inputs=("modal_bases",),
    version=1,
    description="LGS-path NCPA LUT over elevation × derotation × sodium altitude.",
    estimate=_lut_estimate,
    gate=GateCoverage(
        ("algebraic", "closed_loop"),
        ("ncpa_lut_*",),
        reason="the presets the RTC loads are interpolated from it: judged at conditions "
        "over its axes against the runner's own NCPA truth (its newest version, the one "
        "the presets read)",
    ),
)


def _gain(ctx: StageContext) -> StageResult:
    from morfeo_calib.ncpa.gain import gain_table, reconstructor_noise_gain

    cfg = ctx.cfg
    r = ctx.inputs["ref_reconstructor"]
    observed = np.asarray(r.datasets["observed"].data, dtype=int)
    propagation = reconstructor_noise_gain(np.asarray(r.datasets["R"].data, dtype=float), observed)
    t = gain_table(cfg, propagation)
    cell = ("r_magnitude", "frame_rate")
    return StageResult(
        {
            "r_magnitude": Dataset(t.r_magnitudes, "mag", ("r_magnitude",)),
            "frame_rate_hz": Dataset(t.frame_rates_hz, "Hz", ("frame_rate",)),
            "gain": Dataset(t.gain, "1", cell),
            "noise": Dataset(t.noise_m, "m", cell),
            "tiqsa_leak": Dataset(t.tiqsa_m, "m", cell),
            "tracking": Dataset(t.tracking_m, "m", cell),
            "modal_noise": Dataset(t.modal_noise_m, "m", cell),
        },
        {
            "delay_frames": float(cfg.loops.ref.delay_frames),
            "cost": "noise² + TIQSA leak² + NCPA tracking² per Ref mode (docs/ncpa.md)",
            "max_tiqsa_leak_nm": float(cfg.ncpa.ref_gain.max_tiqsa_leak_nm),
        },
    )


_GAIN_CELL = ("r_magnitude", "frame_rate")
REF_GAIN_LUT = ProductType(
    "ref_gain_lut",
    1,
    "Ref integrator gain per (NGS R magnitude, frame rate) minimising noise + TIQSA "
    "leakage + NCPA tracking, with the cost terms [m RMS].",
    datasets=(
        DatasetSpec("r_magnitude", "mag", ("r_magnitude",), "NGS R magnitude nodes"),
        DatasetSpec("frame_rate_hz", "Hz", ("frame_rate",), "Ref frame-rate nodes"),
        DatasetSpec("gain", "1", _GAIN_CELL, "optimal Ref integrator gain"),
        DatasetSpec("noise", "m", _GAIN_CELL, "noise term at that gain"),
        DatasetSpec("tiqsa_leak", "m", _GAIN_CELL, "TIQSA leak at that gain"),
        DatasetSpec("tracking", "m", _GAIN_CELL, "NCPA-drift tracking error at that gain"),
        DatasetSpec("modal_noise", "m", _GAIN_CELL, "open-loop modal noise per frame"),
    ),
)

STAGE_GAIN = Stage(
    name="ref_gain_lut",
    product_type=REF_GAIN_LUT,
    compute=_gain,
    reads=(
        "telescope",
        "ngs",
        "wfs",
        "ngs_centroiding",
        "atmosphere",
        "loops.ref",
        "ncpa.ref_gain",
    ),
    inputs=("ref_reconstructor",),
    # 2: NGS slope noise of the windowed CoG (ngs_centroiding)
    version=2,
    description="Ref integrator gain per (NGS R magnitude, frame rate).",
    estimate=lambda cfg: Estimate(memory_bytes=1e6, flops=1e8),
    gate=GateCoverage(
        ("algebraic",),
        ("ref_gain_lut_*",),
        reason="the Ref gain the RTC sets per NGS magnitude and rate, against the runner's "
        "own optimum of the Ref loop (noise + drift)",
    ),
)

STAGES = (STAGE_LUT, STAGE_GAIN)
