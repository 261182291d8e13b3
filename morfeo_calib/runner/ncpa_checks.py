"""The gate's algebraic checks of the NCPA look-up table, ``ncpa_lut_*`` (issue 29).

Whenever the store holds the configuration's ``ncpa_lut`` (the newest version of its
lineage, :func:`~morfeo_calib.ncpa.lut.lut_head`: the one ``ncpa preset`` and the RTC
load), the gate compares it with the runner's own NCPA truth
(:func:`~morfeo_calib.runner.ncpa_truth.lgs_coefficients`, written from the documented
model independently of :mod:`morfeo_calib.ncpa.model`; for a measured table,
``ncpa.lgs_table_path``, the file's nodes with the runner's own trilinear interpolation,
:class:`Truth`):

* ``ncpa_lut_axes``: the table's axes against the configured nodes (elevations,
  derotation step, sodium altitudes; a measured table's own) — the largest relative
  node difference, ``inf`` when a count differs or the product does not parse as an NCPA
  LUT (e.g. its coefficients transposed against its axes) — ≤ 1e-9;
* ``ncpa_lut_nodes``: every node's Zernike coefficients against the truth at that node,
  the largest ``‖c − t‖`` over the table's RMS ``‖t‖`` (a node replaced by another's, a
  rolled or flipped table);
* ``ncpa_lut_el<E>_rot<R>_na<H>km``: at a handful of conditions spread over the axes —
  the eight corners of the box at 10 % / 90 % of the elevation and sodium spans and 36° /
  216° of derotation, its centre (50 %, 126°, 50 %) and the gate's own condition (the
  gate's elevation, ``ncpa.validation``'s derotation and sodium altitude when set, else
  100° and the configured sodium altitude) — the LGS part of the preset as
  :func:`~morfeo_calib.ncpa.preset.lgs_offsets` interpolates it from the stored LUT (the
  code ``ncpa preset`` runs), against the truth at that condition: the largest of the
  relative residuals of the Zernike coefficients, of the LGS slope offsets (the LUT's
  slope images times the coefficients, against the runner's own Shack-Hartmann slopes of
  the true OPD, :mod:`~morfeo_calib.runner.sh_model`), and, at the gate's condition, of
  the HO modal offsets ``Mc·s`` with the loop's command matrix against ``Mc`` times the
  runner's slopes — each over the norm of its truth.

* ``ncpa_lut_pupil_dm_fit``: at the gate's condition, the preset's HO modal offsets
  without a command matrix (the LUT's pupil-DM fit ``M·c``, what the RTC applies when no
  command matrix lies within ``ncpa.command_matrix_tolerance_deg``) put on the runner's
  own DMs through the products' M2C, against the true OPD on-axis — relative residual
  ≤ :data:`MAX_PUPIL_FIT_RESIDUAL` = 0.3 (the DM fitting error: 0.034 on mini, 18 % at
  worst for a pure spherical; a sign flip gives 2, zeroed images 1).

Threshold :data:`MAX_RELATIVE_RESIDUAL` = 0.05. Correct mini products (60° gate):
nodes 0 (the model at its own nodes), conditions 0.0043 – 0.0095 (the trilinear
interpolation error; the runner's finite-difference slopes add ≤ 0.4 %), so ≥ 5× inside.
Mutations written into the store (tests/integration/test_gate_ncpa_mutations.py): a sign
flip 2.0 at every condition (nodes 2.6); the table rolled by one derotation node: nodes
0.18, conditions up to 0.22; the 30° node's entries at 60°: nodes 0.21, the gate's
condition 0.22, the centre 0.24; one LGS WFS's slope images with x and y exchanged:
0.38 – 0.74 at every condition; the coefficients transposed (elevation ↔ sodium) or the
elevation axis relabelled 10° off: ``ncpa_lut_axes`` ``inf`` / 0.33. Cost on mini: 1.2 s
(0.7 s of it the runner model of ``ncpa_lut_pupil_dm_fit``).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from morfeo_calib.config.conditions import zenith_from_elevation
from morfeo_calib.runner.checks import GateCheck
from morfeo_calib.runner.checks import check as _check
from morfeo_calib.runner.ncpa_truth import (
    NCPACondition,
    basis_noll,
    lgs_coefficients,
    ncpa_residuals,
)

#: Largest relative residual of the LUT against the runner's truth (module docstring).
MAX_RELATIVE_RESIDUAL = 0.05
#: Largest on-axis relative residual of the pupil-DM fit ``M·c`` (module docstring).
MAX_PUPIL_FIT_RESIDUAL = 0.3
#: Largest relative difference of the table's axes from the configured nodes.
MAX_AXIS_ERROR = 1e-9
#: Fractions of the elevation span, of 360° of derotation, of the sodium span.
CORNERS = ((0.1, 0.9), (0.1, 0.6), (0.1, 0.9))
CENTRE = (0.5, 0.35, 0.5)
#: Derotation of the gate's condition when ``ncpa.validation`` is not set [deg].
GATE_DEROTATION_DEG = 100.0


def head_lut_key(cfg, store) -> str | None:
    """Key of the newest ``ncpa_lut`` of ``cfg``'s lineage in ``store`` (what ``ncpa
    preset`` loads), ``None`` when the store holds none."""
    from morfeo_calib.ncpa.lut import lut_head
    from morfeo_calib.pipeline.build import plan
    from morfeo_calib.pipeline.registry import default_graph

    items = plan(cfg, default_graph(), store, ["ncpa_lut"], [{}])
    root = next(it.key for it in items if it.stage.name == "ncpa_lut")
    return lut_head(store, root) if store.has(root) else None


def gate_condition(cfg, elevation_deg: float) -> NCPACondition:
    """The NCPA condition of the gate at ``elevation_deg`` (module docstring)."""
    v = cfg.ncpa.validation
    if v is not None:
        return NCPACondition(
            float(elevation_deg), v.derotation_deg, v.sodium_altitude_m, v.asterism_rotation_deg
        )
    return NCPACondition(float(elevation_deg), GATE_DEROTATION_DEG, cfg.lgs.sodium_altitude_m)


def conditions(axes, gate: NCPACondition) -> list[tuple[float, float, float]]:
    """The checked conditions (elevation [deg], derotation [deg], sodium [m]): corners,
    centre, the gate's (module docstring)."""
    el, na = axes.elevation_deg, axes.sodium_altitude_m

    def at(fe: float, fr: float, fh: float) -> tuple[float, float, float]:
        return (
            float(el[0] + fe * (el[-1] - el[0])),
            float(360.0 * fr),
            float(na[0] + fh * (na[-1] - na[0])),
        )

    out = [at(a, b, c) for a in CORNERS[0] for b in CORNERS[1] for c in CORNERS[2]]
    out.append(at(*CENTRE))
    out.append((gate.elevation_deg, gate.derotation_deg, gate.sodium_altitude_m))
    return out


def condition_label(el: float, rot: float, na: float) -> str:
    return f"ncpa_lut_el{round(el)}_rot{round(rot) % 360}_na{round(na / 1000.0)}km"


def axis_error(cfg, axes, truth: Truth | None = None) -> float:
    """Largest relative difference of the LUT's axes from the configured nodes, or from a
    measured table's (``truth``), ``inf`` when a count differs."""
    ncpa = cfg.ncpa
    if truth is not None and truth.nodes is not None:
        e, n_rot, h, _ = truth.nodes
        el_want, na_want = np.asarray(e, float), np.asarray(h, float)
    else:
        n_rot = int(round(360.0 / ncpa.derotation_step_deg))
        el_want = np.asarray(ncpa.elevation_nodes_deg, dtype=float)
        na_want = np.asarray(ncpa.sodium_altitude_nodes_m, dtype=float)
    pairs = (
        (axes.elevation_deg, el_want),
        (axes.derotation_deg, np.arange(n_rot) * (360.0 / n_rot)),
        (axes.sodium_altitude_m, na_want),
    )
    err = 0.0
    for got, want in pairs:
        if got.shape != want.shape:
            return math.inf
        err = max(err, float(np.max(np.abs(got - want) / np.maximum(np.abs(want), 1.0))))
    return err


def _relative(x: np.ndarray, truth: np.ndarray, scale: float | None = None) -> float:
    d = float(np.linalg.norm(np.asarray(x, dtype=float) - truth))
    s = float(np.linalg.norm(truth)) if scale is None else scale
    if s > 0:
        return d / s
    return 0.0 if d == 0 else math.inf


def runner_lgs_slopes(cfg, basis) -> dict:
    """Per LGS WFS, the runner's slopes [rad per m RMS] of each unit Zernike of ``basis``
    (its own sampling at ``validation.oversampling``, lenslet axes, true pupil image)."""
    from morfeo_calib.modes.zernike import zernike_basis
    from morfeo_calib.runner.phase_screens import screen_pixel_m
    from morfeo_calib.runner.sh_model import subaperture_sampling

    px = screen_pixel_m(cfg, int(cfg.validation.oversampling))
    out = {}
    for w in cfg.wfs:
        if w.kind == "lgs":
            smp = subaperture_sampling(cfg, w, px, "lenslet")
            z = zernike_basis(list(basis), smp.x, smp.y, 0.5 * cfg.telescope.diameter_m)
            out[w.name] = np.asarray(smp.slopes(z))
    return out


class Truth:
    """The runner's LGS-path NCPA truth [m RMS] on ``basis`` at any condition: the model
    ``ncpa.lgs_terms`` (:func:`~morfeo_calib.runner.ncpa_truth.lgs_coefficients`), or for
    a measured table (``ncpa.lgs_table_path``: the measurement is the truth) the file's
    nodes, read and checked against its SHA-256 by
    :func:`~morfeo_calib.ncpa.measured.read_lgs_table`, interpolated here (:func:`trilinear`)."""

    def __init__(self, cfg, basis) -> None:
        self.cfg, self.basis = cfg, tuple(basis)
        self.nodes = None
        if cfg.ncpa.lgs_table_path is not None:
            from morfeo_calib.ncpa.measured import read_lgs_table

            axes, table = read_lgs_table(cfg.ncpa, self.basis)
            self.nodes = (axes.elevation_deg, axes.derotation_deg.size,
                          axes.sodium_altitude_m, table)  # fmt: skip

    def at(self, el: float, rot: float, na: float) -> np.ndarray:
        if self.nodes is None:
            h0 = self.cfg.lgs.sodium_altitude_m
            return lgs_coefficients(self.cfg.ncpa, self.basis, el, rot, na, h0)
        e, n_rot, h, table = self.nodes
        return trilinear(e, n_rot, h, table, el, rot, na)


def _bracket(nodes: np.ndarray, x: float) -> tuple[int, int, float]:
    """Lower and upper node and the upper's weight; the edge node beyond the ends."""
    if nodes.size == 1 or x <= nodes[0]:
        return 0, 0, 0.0
    if x >= nodes[-1]:
        return nodes.size - 1, nodes.size - 1, 0.0
    i = int(np.searchsorted(nodes, x, side="right")) - 1
    return i, i + 1, float((x - nodes[i]) / (nodes[i + 1] - nodes[i]))


def trilinear(el_nodes, n_rot: int, na_nodes, table, el: float, rot: float, na: float):
    """The runner's own trilinear interpolation of ``table`` (n_el, n_rot, n_na, k) on
    increasing elevation and sodium nodes (the edge value beyond them) and ``n_rot``
    uniform derotation nodes from 0° (periodic)."""
    i0, i1, wi = _bracket(np.asarray(el_nodes, float), float(el))
    k0, k1, wk = _bracket(np.asarray(na_nodes, float), float(na))
    u = (float(rot) % 360.0) / (360.0 / n_rot)
    j0 = int(math.floor(u)) % n_rot
    j1, wj = (j0 + 1) % n_rot, u - math.floor(u)
    out = np.zeros(table.shape[-1])
    for i, fi in ((i0, 1 - wi), (i1, wi)):
        for j, fj in ((j0, 1 - wj), (j1, wj)):
            for k, fk in ((k0, 1 - wk), (k1, wk)):
                out += fi * fj * fk * table[i, j, k]
    return out


def truth_table(truth: Truth, axes) -> np.ndarray:
    """The runner's truth on every node of ``axes``: (n_el, n_rot, n_na, len(basis)) [m]."""
    out = np.zeros(axes.shape + (len(truth.basis),))
    for i, e in enumerate(axes.elevation_deg):
        for j, r in enumerate(axes.derotation_deg):
            for k, h in enumerate(axes.sodium_altitude_m):
                out[i, j, k] = truth.at(e, r, h)
    return out


def pupil_fit_residual(cfg, m2c: dict, basis, modal: np.ndarray, truth: np.ndarray) -> float:
    """On-axis relative residual of the HO modal offsets ``modal`` [m, DM modes stacked in
    configuration order] put on the runner's own DMs (through the products' M2C ``m2c``)
    against the true pupil-plane OPD of Zernike ``truth`` [m] on its science pupil, piston
    removed (a model without atmosphere, one direction ring)."""
    from morfeo_calib.modes.zernike import zernike_basis
    from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions

    opt = RunnerOptions(
        atmosphere=False,
        duration_s=0.01,
        subharmonic_levels=0,
        field_step_arcsec=1e4,
        oversampling=int(cfg.validation.oversampling),
    )
    pm = PhysicalModel(cfg, zenith_angle_deg=0.0, options=opt)
    commands, start = [], 0
    for d in cfg.dms:
        n = m2c[d.name].shape[1]
        commands.append(np.asarray(m2c[d.name]) @ modal[start : start + n])
        start += n
    on_axis = int(np.argmin(np.hypot(*pm.directions.theta.T)))
    opd = pm.dm_science_opd(np.concatenate(commands))[on_axis]
    sp = pm.science_pupil
    z = zernike_basis(list(basis), sp.x, sp.y, 0.5 * cfg.telescope.diameter_m) @ truth
    return _relative(opd - opd.mean(), z - z.mean())


def ncpa_lut_checks(
    cfg,
    store,
    elevation_deg: float,
    mc: np.ndarray | None = None,
    mc_key: str | None = None,
    m2c: dict | None = None,
) -> tuple[tuple[GateCheck, ...], dict]:
    """The ``ncpa_lut_*`` checks (module docstring) of the store's head LUT and their
    figures; none when the store holds no LUT of ``cfg``. ``mc``: the loop's command
    matrix (HO modes × LGS slopes, key ``mc_key``): the preset's HO modal offsets are
    ``Mc·s`` with ``s`` its LGS slope offsets stacked in configuration order (what
    :func:`~morfeo_calib.ncpa.preset.lgs_modal_images` computes); ``m2c``: the products'
    M2C per DM, for ``ncpa_lut_pupil_dm_fit`` (module docstring; skipped without)."""
    from morfeo_calib.errors import MorfeoError
    from morfeo_calib.ncpa.lut import NCPALut
    from morfeo_calib.ncpa.preset import lgs_offsets

    key = head_lut_key(cfg, store)
    if key is None:
        return (), {}
    th = MAX_RELATIVE_RESIDUAL
    try:
        lut = NCPALut.from_product(store.read(key))
    except (ValueError, KeyError, IndexError) as exc:
        return (_check("ncpa_lut_axes", math.inf, MAX_AXIS_ERROR, "<=", products=(key,)),), {
            "lut_key": key,
            "error": str(exc),
        }
    basis = basis_noll(cfg.ncpa)
    source = Truth(cfg, basis)
    checks = [_check("ncpa_lut_axes", axis_error(cfg, lut.axes, source), MAX_AXIS_ERROR, "<=",
                     products=(key,))]  # fmt: skip
    if tuple(lut.basis_noll) != basis:
        checks[0] = _check("ncpa_lut_axes", math.inf, MAX_AXIS_ERROR, "<=", products=(key,))
        return tuple(checks), {"lut_key": key, "error": f"basis {lut.basis_noll} != {basis}"}
    if not math.isfinite(checks[0].value):
        return tuple(checks), {"lut_key": key, "error": "axes differ from the nodes"}
    truth = truth_table(source, lut.axes)
    scale = float(np.sqrt(np.mean(np.sum(truth**2, axis=-1))))
    node_err = max(
        _relative(lut.coefficients[n], truth[n], scale) for n in np.ndindex(*lut.axes.shape)
    )
    checks.append(_check("ncpa_lut_nodes", node_err, th, "<=", products=(key,)))
    g = runner_lgs_slopes(cfg, basis)
    gate = gate_condition(cfg, elevation_deg)
    conds = conditions(lut.axes, gate)
    figures: dict = {"lut_key": key, "lut_version": lut.version, "conditions": {}}
    for n, (el, rot, na) in enumerate(conds):
        is_gate = n == len(conds) - 1
        name = condition_label(el, rot, na)
        if is_gate and name in figures["conditions"]:
            name += "_gate"
        use_mc = is_gate and mc is not None
        t = source.at(el, rot, na)
        try:
            c, slopes, fit, _, _, _ = lgs_offsets(cfg, lut, el, rot, na)
        except (MorfeoError, ValueError) as exc:
            figures["conditions"][name] = {"error": str(exc)}
            checks.append(_check(name, math.inf, th, "<=", products=(key,)))
            continue
        s_true = np.concatenate([g[w] @ t for w in g])
        s_lut = np.concatenate([np.asarray(slopes[w]) for w in g])
        parts = {"coefficients": _relative(c, t), "slope_offsets": _relative(s_lut, s_true)}
        if use_mc:
            assert mc is not None
            ok = mc.shape[1] == s_lut.size
            parts["modal_offsets"] = _relative(mc @ s_lut, mc @ s_true) if ok else math.inf
        figures["conditions"][name] = {
            "condition": [el, rot, na],
            "truth_rms_nm": float(np.linalg.norm(t) / 1e-9),
            **parts,
        }
        used = (key, mc_key) if use_mc else (key,)
        checks.append(_check(name, max(parts.values()), th, "<=", products=used))
        if is_gate and m2c is not None:  # the preset without a command matrix: M·c
            try:
                res = pupil_fit_residual(cfg, m2c, basis, np.asarray(fit), t)
            except ValueError:
                res = math.inf
            figures["pupil_dm_fit"] = res
            checks.append(_check("ncpa_lut_pupil_dm_fit", res, MAX_PUPIL_FIT_RESIDUAL, "<=",
                                 products=(key,)))  # fmt: skip
    figures["gate_condition"] = name
    figures["truth"] = "model" if source.nodes is None else "measured_table"
    return tuple(checks), figures


def ncpa_table_checks(cfg, store, products, report, elevation_deg: float):
    """``report`` (a :class:`~morfeo_calib.runner.gate.GateReport`) with the algebraic
    checks of the NCPA LUT (``ncpa_lut_*``, :func:`ncpa_lut_checks`) and of the Ref gain
    table (``ref_gain_lut_*``, :mod:`~morfeo_calib.runner.ref_gain_checks`) when the
    store holds them, their figures (``metrics["ncpa_lut"]``, ``metrics["ref_gain_lut"]``)
    and their keys (``products``); ``products``: the loop's
    :class:`~morfeo_calib.runner.loop.LoopProducts` (its ``Mc`` and Ref loop)."""
    from dataclasses import replace

    from morfeo_calib.config.conditions import zenith_from_elevation
    from morfeo_calib.runner.ref_gain_checks import ref_gain_checks

    mc_key = products.keys.get("command_matrix")
    lut, lut_fig = ncpa_lut_checks(cfg, store, elevation_deg, products.mc, mc_key, products.m2c)
    zenith = zenith_from_elevation(elevation_deg)
    gain, gain_fig = ref_gain_checks(cfg, store, products.truth, zenith)
    presets = stored_preset_checks(cfg, store, elevation_deg)
    metrics = dict(report.metrics)
    keys = dict(report.products)
    for name, fig in (("ncpa_lut", lut_fig), ("ref_gain_lut", gain_fig)):
        if fig:
            metrics[name] = fig
            keys[name] = str(fig.get("lut_key") or fig.get("key"))
    checks = report.checks + lut + gain + presets
    return replace(report, checks=checks, metrics=metrics, products=keys)


def stored_preset_checks(cfg, store, elevation_deg: float) -> tuple[GateCheck, ...]:
    """The checks of every ``ncpa_preset`` the store holds for ``cfg`` at the gate's
    elevation (what ``ncpa preset`` wrote for the RTC): ``ncpa_preset_<key>_lut`` — its LGS
    coefficients and slope offsets against those the preset's own code interpolates from
    the LUT it names (relative, ≤ 1e-6: the stored preset is the LUT's), and
    ``ncpa_preset_<key>_truth`` — its LGS coefficients against the runner's own NCPA at its
    condition (≤ :data:`MAX_RELATIVE_RESIDUAL`). A preset whose LUT is not in the store, or
    that does not parse, fails with ``inf``."""
    from morfeo_calib.config.loader import config_sha256
    from morfeo_calib.errors import MorfeoError
    from morfeo_calib.ncpa.lut import NCPALut
    from morfeo_calib.ncpa.preset import lgs_offsets

    sha = config_sha256(cfg)
    out: list[GateCheck] = []
    basis = basis_noll(cfg.ncpa)
    source: Truth | None = None
    for e in store.entries("ncpa_preset"):
        c = e.conditions
        if e.config_sha256 != sha or not math.isclose(
            float(c.get("elevation_deg", math.nan)), float(elevation_deg), abs_tol=1e-9
        ):
            continue  # fmt: skip
        name = f"ncpa_preset_{e.key[:12]}"
        el, rot, na = (
            float(c[k]) for k in ("elevation_deg", "derotation_deg", "sodium_altitude_m")
        )
        try:
            preset = store.read(e.key)
            lut_key = preset.inputs["ncpa_lut"]
            lut = NCPALut.from_product(store.read(lut_key))
            coef, slopes, _, _, _, _ = lgs_offsets(cfg, lut, el, rot, na)
            stored_c = np.asarray(preset.datasets["lgs/coefficients"].data, float)
            stored_s = np.concatenate([np.asarray(preset.datasets[f"lgs/slope_offsets/{w}"].data)
                                       for w in slopes])  # fmt: skip
            lut_s = np.concatenate([np.asarray(slopes[w]) for w in slopes])
            consistent = max(_relative(stored_c, coef), _relative(stored_s, lut_s))
            if source is None:
                source = Truth(cfg, basis)
            truth = _relative(stored_c, source.at(el, rot, na)) if tuple(lut.basis_noll) == basis \
                else math.inf  # fmt: skip
            read: tuple[str, ...] = (e.key, lut_key)
        except (KeyError, ValueError, IndexError, MorfeoError):
            consistent = truth = math.inf
            read = (e.key,)
        out += [
            _check(f"{name}_lut", consistent, 1e-6, "<=", products=read),
            _check(f"{name}_truth", truth, MAX_RELATIVE_RESIDUAL, "<=", products=read),
        ]
    return tuple(out)


def gate_ncpa(cfg, store, products, report):
    """The gate's closed-loop NCPA check (``ncpa.validation``; :class:`~morfeo_calib.config.
    models.NCPAValidation`): ``report`` with ``metrics["ncpa"]`` (:func:`ncpa_residuals`
    [nm], the condition, the LUT and preset used) and the check
    ``ncpa_preset_residual_ratio``. The preset is the one the RTC would load: made by
    :func:`~morfeo_calib.ncpa.preset.make_preset` (the code of ``ncpa preset``) from the
    store's newest version of the configuration's LUT, with the loop's command matrix —
    never a LUT recomputed here; without a LUT in the store the check is not made
    (``metrics["ncpa"]["skipped"]``)."""
    from morfeo_calib.ncpa.lut import NCPALut
    from morfeo_calib.ncpa.preset import make_preset

    v = cfg.ncpa.validation
    metrics = dict(report.metrics)
    key = head_lut_key(cfg, store)
    if key is None:
        metrics["ncpa"] = {"skipped": "no ncpa_lut of this configuration in the store"}
        return dataclasses.replace(report, metrics=metrics)
    lut = NCPALut.from_product(store.read(key))
    mc_key = products.keys.get("command_matrix")
    mc = store.read(mc_key) if mc_key else None
    cond = NCPACondition(
        v.elevation_deg, v.derotation_deg, v.sodium_altitude_m, v.asterism_rotation_deg
    )
    preset = make_preset(
        cfg,
        lut,
        cond.elevation_deg,
        cond.derotation_deg,
        cond.sodium_altitude_m,
        cond.asterism_rotation_deg,
        command_matrix=mc,
    )
    res = ncpa_residuals(
        cfg,
        products,
        preset,
        cond,
        zenith_angle_deg=zenith_from_elevation(v.elevation_deg),
        steps=v.steps,
        ref_steps=v.ref_steps,
        ref_speedup=v.ref_speedup,
    )
    ratio = res["at_preset"] / res["uncorrected"] if res["uncorrected"] > 0 else math.inf
    metrics["ncpa"] = {
        "residual_nm": res,
        "condition": dataclasses.asdict(cond),
        "lut_key": lut.key,
        "lut_version": lut.version,
        "preset_key": preset.key,
        "modal_offsets_from": preset.metadata["modal_offsets_from"],
    }
    from morfeo_calib.runner.coverage import ho_keys, truth_keys

    read = [key, *ho_keys(products.keys)]
    if products.truth is not None:
        read += truth_keys(products.keys, ())  # its Ref loop (the LUT entries: lut_* checks)
    check = _check("ncpa_preset_residual_ratio", ratio, v.max_preset_residual_ratio, "<=",
                   products=read)  # fmt: skip
    return dataclasses.replace(report, metrics=metrics, checks=report.checks + (check,))
