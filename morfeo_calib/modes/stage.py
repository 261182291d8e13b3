"""Stage ``modal_bases``: the controlled modes of every DM and reconstruction layer.

Independent of the observing conditions (planes sit at fixed distances along the line of
sight), so one product serves every elevation. Per plane ``P`` (a DM name or ``L{i}``):

* ``P/m2c`` [m of command per m RMS of mode] (actuator, mode), from
  :func:`morfeo_calib.modes.planes.modal_basis`;
* ``P/positions`` [m] (actuator, xy), the zonal grid in the plane frame;
* ``P/variances`` [m²] (mode), KL modal variances of the whole profile at zenith, when
  the basis is KL.
"""

from __future__ import annotations

from morfeo_calib.config.models import DeformableMirror
from morfeo_calib.modes.planes import ModalBasis, modal_basis, plane_models
from morfeo_calib.pipeline.stage import Estimate, Stage, StageContext, StageResult
from morfeo_calib.products.product import Dataset, Product
from morfeo_calib.products.registry import LOOP_CHECKS, DatasetSpec, GateCoverage, ProductType

#: Every DM field but its mis-registration: the bases are those of the ideal (virtual) DMs,
#: so a new mis-registration estimate does not rebuild them.
DM_GEOMETRY_READS = tuple(
    f"dms.*.{name}" for name in DeformableMirror.model_fields if name != "misregistration"
)

READS = (
    "telescope",
    "atmosphere.seeing_arcsec",
    "atmosphere.r0_m",
    "atmosphere.reference_wavelength_nm",
    "atmosphere.outer_scale_m",
    *DM_GEOMETRY_READS,
    "reconstruction",
)


def compute(ctx: StageContext) -> StageResult:
    cfg = ctx.cfg
    planes = plane_models(cfg)
    names = list(planes)
    bases = ctx.map(lambda n: modal_basis(cfg, planes[n]), names)
    datasets: dict[str, Dataset] = {}
    meta = {}
    for name, basis in zip(names, bases, strict=True):
        pm = planes[name]
        datasets[f"{name}/m2c"] = Dataset(basis.m2c, "m/m", ("actuator", "mode"))
        datasets[f"{name}/positions"] = Dataset(pm.positions, "m", ("actuator", "xy"))
        if basis.variances is not None:
            datasets[f"{name}/variances"] = Dataset(basis.variances, "m^2", ("mode",))
        meta[name] = {
            "kind": pm.kind,
            "distance_m": pm.distance_m,
            "basis": pm.basis,
            "first_mode": basis.first_mode,
            "n_modes": int(basis.m2c.shape[1]),
            "n_actuators": pm.n_actuators,
            "metapupil_m": pm.metapupil_m,
        }
    return StageResult(datasets, {"planes": meta})


def bases_from_product(product: Product) -> dict[str, ModalBasis]:
    """The :class:`ModalBasis` of every plane stored in a ``modal_basis`` product."""
    out = {}
    for name, meta in product.metadata["planes"].items():
        var = product.datasets.get(f"{name}/variances")
        out[name] = ModalBasis(
            name,
            product.datasets[f"{name}/m2c"].data,
            int(meta["first_mode"]),
            None if var is None else var.data,
        )
    return out


def _estimate(cfg) -> Estimate:
    """Dense covariance and eigen-decomposition of each plane's zonal grid."""
    from morfeo_calib.config import derived

    n = [len(derived.dm_actuator_positions(cfg, dm)) for dm in cfg.dms]
    n += [len(derived.layer_grid_positions(cfg, ly)) for ly in cfg.reconstruction]
    return Estimate(
        memory_bytes=float(max(3 * 8 * k * k for k in n)),
        flops=float(sum(10 * k**3 for k in n)),
    )


MODAL_BASIS = ProductType(
    "modal_basis",
    1,
    "Modes-to-commands M2C[actuator, mode] of every DM and reconstruction layer [m per m "
    "RMS], with the actuator positions [m] and the KL modal variances [m²].",
    datasets=(
        DatasetSpec("*/m2c", "m/m", ("actuator", "mode"), "modes to commands of one plane"),
        DatasetSpec("*/positions", "m", ("actuator", "xy"), "actuator grid, plane frame"),
        DatasetSpec("*/variances", "m^2", ("mode",), "KL modal variances at zenith", False),
    ),
)

STAGE = Stage(
    name="modal_bases",
    product_type=MODAL_BASIS,
    compute=compute,
    reads=READS,
    description="KL / Zernike / zonal modal bases of every DM and layer.",
    estimate=_estimate,
    gate=GateCoverage(
        ("algebraic", "closed_loop"),
        (
            "dm_interaction_*",
            "reference_model_residual_ratio",
            "ref_lut_*",
            "ref_step_gain_error",
            *LOOP_CHECKS,
        ),  # fmt: skip
        reason="the RTC's modes-to-commands M2C: the DM modes' slopes against the runner's "
        "own DM and SH models, and every loop driving the DMs through it",
    ),
)

__all__ = ["STAGE", "bases_from_product"]
