"""Physical and cross-field checks of a structurally valid :class:`SystemConfig`.

Each check returns :class:`~morfeo_calib.errors.ConfigProblem` objects whose ``loc``
names the YAML path of the offending field, so that the CLI can print one line per
problem with the file's line number. Structural checks (types, signs, unknown keys) are
pydantic's; the ones here need several fields at once or the derived geometry.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

from morfeo_calib.config import derived
from morfeo_calib.config.models import Controller, IIRFilter, Loop, SystemConfig
from morfeo_calib.control import analysis
from morfeo_calib.control.transfer import complementary_equivalent, iir, integrator
from morfeo_calib.errors import ConfigProblem

#: Tolerances of the checks, stated once.
CN2_SUM_TOL = 1e-6
PROJECTION_WEIGHT_TOL = 1e-3
RATE_RATIO_TOL = 1e-6
#: Largest side [elements] of a zonal grid (DM actuators, reconstruction layer): full
#: MORFEO needs ~90, 1024 is a DM pitch of ~4 cm over the 41 m meta-pupil of M4. Checked
#: from the sizes alone, before any grid is built, so that validating a pitch of 1e-4 m
#: takes no memory.
MAX_GRID_SIDE = 1024


def is_multiple_or_submultiple(t: float, cycle: float, tol: float = RATE_RATIO_TOL) -> bool:
    """True when ``t/cycle`` or ``cycle/t`` is a positive integer (to ``tol`` relative)."""
    for r in (t / cycle, cycle / t):
        if r >= 1 - tol and abs(r - round(r)) <= tol * r:
            return True
    return False


def _atmosphere(cfg: SystemConfig) -> Iterator[ConfigProblem]:
    atm = cfg.atmosphere
    loc = ("atmosphere",)
    if (atm.seeing_arcsec is None) == (atm.r0_m is None):
        yield ConfigProblem(loc, "give exactly one of 'seeing_arcsec' or 'r0_m'", has_value=False)
    n = len(atm.heights_m)
    if n == 0:
        yield ConfigProblem(loc + ("heights_m",), "the profile needs at least one layer", ())
    for key in ("cn2_fractions", "wind_speed_m_s", "wind_direction_deg"):
        seq = getattr(atm, key)
        if len(seq) != n:
            yield ConfigProblem(
                loc + (key,),
                f"has {len(seq)} entries but heights_m has {n}",
                list(seq),
            )
    s = sum(atm.cn2_fractions)
    if abs(s - 1.0) > CN2_SUM_TOL:
        yield ConfigProblem(
            loc + ("cn2_fractions",),
            f"Cn² fractions must sum to 1 within {CN2_SUM_TOL:g}; they sum to {s:.9g}",
            list(atm.cn2_fractions),
        )
    if atm.heights_m and max(atm.heights_m) >= cfg.lgs.sodium_altitude_m:
        yield ConfigProblem(
            loc + ("heights_m",),
            "turbulence above the sodium layer (lgs.sodium_altitude_m = "
            f"{cfg.lgs.sodium_altitude_m:g} m)",
            max(atm.heights_m),
        )


def _lgs(cfg: SystemConfig) -> Iterator[ConfigProblem]:
    lgs = cfg.lgs
    if not lgs.position_angles_deg:
        yield ConfigProblem(("lgs", "position_angles_deg"), "needs at least one LGS", ())
    if lgs.launch_position_angles_deg is not None and len(lgs.launch_position_angles_deg) != len(
        lgs.position_angles_deg
    ):
        yield ConfigProblem(
            ("lgs", "launch_position_angles_deg"),
            f"needs one entry per LGS ({len(lgs.position_angles_deg)})",
            list(lgs.launch_position_angles_deg),
        )
    fov = 0.5 * cfg.telescope.technical_fov_arcsec
    if lgs.radius_arcsec > fov:
        yield ConfigProblem(
            ("lgs", "radius_arcsec"),
            f"outside the technical field (radius {fov:g}″)",
            lgs.radius_arcsec,
        )
    # The range is smallest at zenith: check there, so every elevation is safe.
    h_na = lgs.sodium_altitude_m
    for i, layer in enumerate(cfg.reconstruction):
        if layer.distance_m >= h_na:
            yield ConfigProblem(
                ("reconstruction", i, "distance_m"),
                f"beyond the LGS range at zenith ({h_na:g} m)",
                layer.distance_m,
            )
    for i, dm in enumerate(cfg.dms):
        if dm.conjugation_m >= h_na:
            yield ConfigProblem(
                ("dms", i, "conjugation_m"),
                f"beyond the LGS range at zenith ({h_na:g} m)",
                dm.conjugation_m,
            )


def _ngs(cfg: SystemConfig) -> Iterator[ConfigProblem]:
    fov = 0.5 * cfg.telescope.technical_fov_arcsec
    seen: set[str] = set()
    lgs_names = {f"LGS{k + 1}" for k in range(len(cfg.lgs.position_angles_deg))}
    for i, s in enumerate(cfg.ngs):
        if s.name in seen or s.name in lgs_names:
            yield ConfigProblem(("ngs", i, "name"), "duplicate guide-star name", s.name)
        seen.add(s.name)
        if s.radius_arcsec > fov:
            yield ConfigProblem(
                ("ngs", i, "radius_arcsec"),
                f"outside the technical field (radius {fov:g}″)",
                s.radius_arcsec,
            )


def _wfs(cfg: SystemConfig) -> Iterator[ConfigProblem]:
    srcs = {f"LGS{k + 1}": "lgs" for k in range(len(cfg.lgs.position_angles_deg))}
    ngs_bands = {s.name: s.magnitudes for s in cfg.ngs}
    srcs.update({s.name: "ngs" for s in cfg.ngs})
    cycle = 1.0 / cfg.loops.ho.rate_hz
    names: set[str] = set()
    for i, w in enumerate(cfg.wfs):
        loc = ("wfs", i)
        if w.name in names:
            yield ConfigProblem(loc + ("name",), "duplicate WFS name", w.name)
        names.add(w.name)
        kind = srcs.get(w.source)
        if kind is None:
            yield ConfigProblem(
                loc + ("source",), f"unknown guide star; known: {sorted(srcs)}", w.source
            )
        elif (w.kind == "lgs") != (kind == "lgs"):
            want = "an LGS" if w.kind == "lgs" else "a natural guide star"
            yield ConfigProblem(loc + ("source",), f"a '{w.kind}' WFS needs {want}", w.source)
        elif kind == "ngs" and w.band not in ngs_bands[w.source]:
            yield ConfigProblem(
                loc + ("band",),
                f"guide star '{w.source}' has no magnitude in this band "
                f"(has {sorted(ngs_bands[w.source])})",
                w.band,
            )
        window = w.pixels_per_subap * w.pixel_scale_arcsec
        if w.fov_arcsec > window * (1 + 1e-9):
            yield ConfigProblem(
                loc + ("fov_arcsec",),
                f"field stop larger than the pixel window ({w.pixels_per_subap} px × "
                f"{w.pixel_scale_arcsec:g}″ = {window:g}″)",
                w.fov_arcsec,
            )
        t = 1.0 / w.frame_rate_hz
        if not is_multiple_or_submultiple(t, cycle):
            yield ConfigProblem(
                loc + ("frame_rate_hz",),
                f"integration time {t * 1e3:g} ms is not an integer multiple or "
                f"sub-multiple of the HO cycle ({cycle * 1e3:g} ms)",
                w.frame_rate_hz,
            )
        elif w.kind == "ref" and w.frame_rate_hz > cfg.loops.ho.rate_hz * (1 + RATE_RATIO_TOL):
            yield ConfigProblem(
                loc + ("frame_rate_hz",),
                f"integration time {t * 1e3:g} ms is shorter than the HO cycle "
                f"({cycle * 1e3:g} ms): Ref frames are read on the HO cycle, use a whole "
                "number of HO cycles (a LO WFS may also use a sub-multiple)",
                w.frame_rate_hz,
            )
        if w.kind == "lgs" and abs(w.frame_rate_hz - cfg.loops.ho.rate_hz) > 1e-9:
            yield ConfigProblem(
                loc + ("frame_rate_hz",),
                f"an LGS WFS runs at the HO loop rate ({cfg.loops.ho.rate_hz:g} Hz)",
                w.frame_rate_hz,
            )
        if kind is not None and derived.n_valid_subapertures(cfg, w) == 0:
            yield ConfigProblem(
                loc + ("illumination_threshold",),
                "no subaperture is valid with this threshold",
                w.illumination_threshold,
            )


def grid_side(cfg: SystemConfig, distance_m: float, pitch_m: float) -> int:
    """Side [elements] of the square grid :func:`derived.plane_grid` would build."""
    outer = 0.5 * derived.plane_metapupil_m(cfg, distance_m)
    ratio = outer / pitch_m + 0.5
    if not math.isfinite(ratio) or ratio > 1e9:
        return 2**31
    return 2 * (math.ceil(ratio) + 1) + 1


def _grid_too_large(cfg: SystemConfig, loc: tuple, distance_m: float, pitch_m: float):
    side = grid_side(cfg, distance_m, pitch_m)
    if side <= MAX_GRID_SIDE:
        return None
    meta = derived.plane_metapupil_m(cfg, distance_m)
    return ConfigProblem(
        loc,
        f"a grid of {side}×{side} elements (meta-pupil {meta:.4g} m / pitch {pitch_m:g} m) "
        f"exceeds the bound of {MAX_GRID_SIDE} per side",
        pitch_m,
    )


def _actuator_list(i: int, dm) -> Iterator[ConfigProblem]:
    """An explicit actuator list: on the lattice k·pitch, no duplicates."""
    if dm.actuator_positions_m is None:
        return
    loc = ("dms", i, "actuator_positions_m")
    if dm.influence.kind == "file":
        yield ConfigProblem(loc, "a file influence gives its own actuator positions", None)
        return
    pos = np.array(dm.actuator_positions_m, dtype=float)
    k = pos / dm.pitch_m
    off = np.abs(k - np.round(k)).max(axis=1)
    for j in np.flatnonzero(off > 1e-9)[:1]:
        yield ConfigProblem(
            loc + (int(j),),
            f"not on the actuator lattice k·pitch_m ({dm.pitch_m:g} m)",
            list(dm.actuator_positions_m[j]),
        )
    keys = [tuple(x) for x in np.round(k).astype(np.int64)]
    seen: dict[tuple, int] = {}
    for j, key in enumerate(keys):
        if key in seen:
            yield ConfigProblem(
                loc + (j,), f"duplicate of actuator {seen[key]}", list(dm.actuator_positions_m[j])
            )
            return
        seen[key] = j


def _modes(cfg: SystemConfig) -> Iterator[ConfigProblem]:
    names: set[str] = set()
    for i, dm in enumerate(cfg.dms):
        if dm.name in names:
            yield ConfigProblem(("dms", i, "name"), "duplicate DM name", dm.name)
        names.add(dm.name)
        too_large = _grid_too_large(cfg, ("dms", i, "pitch_m"), dm.conjugation_m, dm.pitch_m)
        if too_large is not None:
            yield too_large
            continue
        bad_list = list(_actuator_list(i, dm))
        if bad_list:
            yield from bad_list
            continue
        if dm.actuator_selection == "influence" and dm.influence.kind != "gaussian":
            yield ConfigProblem(
                ("dms", i, "actuator_selection"),
                "'influence' needs Gaussian influence functions (a file gives its own "
                "actuator positions)",
                dm.actuator_selection,
            )
            continue
        n_act = len(derived.dm_actuator_positions(cfg, dm))
        last = dm.first_mode + dm.n_modes - 1
        # n actuators carry n modes: piston (mode 1) and n − 1 piston-free modes.
        if last > n_act:
            yield ConfigProblem(
                ("dms", i, "n_modes"),
                f"modes {dm.first_mode}…{last} exceed what {n_act} actuators can carry "
                f"(last mode ≤ {n_act})",
                dm.n_modes,
            )
    for i, layer in enumerate(cfg.reconstruction):
        loc = ("reconstruction", i, "pitch_m")
        too_large = _grid_too_large(cfg, loc, layer.distance_m, layer.pitch_m)
        if too_large is not None:
            yield too_large
            continue
        n_el = len(derived.layer_grid_positions(cfg, layer))
        last = layer.first_mode + layer.n_modes - 1
        if last > n_el:
            yield ConfigProblem(
                ("reconstruction", i, "n_modes"),
                f"modes {layer.first_mode}…{last} exceed what the layer grid of {n_el} "
                f"elements (pitch {layer.pitch_m:g} m) can carry",
                layer.n_modes,
            )
    dists = [ly.distance_m for ly in cfg.reconstruction]
    if len(set(dists)) != len(dists):
        yield ConfigProblem(("reconstruction",), "two layers at the same distance", dists)
    yield from _lgs_layer_low_orders(cfg)


#: First Noll index of an LGS system's reconstruction layers: the lowest after tip-tilt and
#: focus (Noll 2–4), the others after the quadratics (focus and the plate scale, Noll 4–6).
LGS_LAYER_FIRST_NOLL = (5, 7)


def lgs_layer_first_nolls(distances_m) -> list[int]:
    """The smallest first Noll index of each reconstruction layer of an LGS system, from the
    layers' distances [m]: :data:`LGS_LAYER_FIRST_NOLL` ``[0]`` for the lowest, ``[1]`` for
    the others."""
    d = list(distances_m)
    lowest = min(range(len(d)), key=d.__getitem__) if d else -1
    return [LGS_LAYER_FIRST_NOLL[0 if i == lowest else 1] for i in range(len(d))]


def _lgs_layer_low_orders(cfg: SystemConfig) -> Iterator[ConfigProblem]:
    """With LGS WFS the HO loop reconstructs from tip-tilt-focus-filtered slopes and the
    LO loops control tip-tilt, focus and the plate scale (seed: the Ref loop starts at
    astigmatism, tip-tilt and focus being the LO loop's); layer modes below
    :data:`LGS_LAYER_FIRST_NOLL` would be estimated from the LGS prior alone and taken as
    Ref modes, fighting the LO loops (measured on mini with the ground layer from Noll 2:
    field tip-tilt 392 nm against 236 nm, the gate's model ratio 1.40 > 1.355)."""
    if not any(w.kind == "lgs" for w in cfg.wfs) or not cfg.reconstruction:
        return
    firsts = lgs_layer_first_nolls(ly.distance_m for ly in cfg.reconstruction)
    for i, (layer, first) in enumerate(zip(cfg.reconstruction, firsts, strict=True)):
        lowest = first == LGS_LAYER_FIRST_NOLL[0]
        if layer.first_mode < first:
            what = "tip-tilt and focus" if lowest else "tip-tilt, focus and plate scale"
            yield ConfigProblem(
                ("reconstruction", i, "first_mode"),
                f"must be ≥ {first} on the {'lowest' if lowest else 'higher'} layer of an "
                f"LGS system: {what} (Noll {2}…{first - 1}) are the LO loops' modes",
                layer.first_mode,
            )


def _projection(cfg: SystemConfig) -> Iterator[ConfigProblem]:
    p = cfg.projection
    if p.field == "custom" and not p.rings:
        yield ConfigProblem(("projection", "rings"), "field 'custom' needs rings", None)
        return
    if p.field != "custom" and p.rings is not None:
        yield ConfigProblem(
            ("projection", "rings"),
            f"rings are given but field is '{p.field}' (a seed Table 4 preset); "
            "set field: custom to use them",
            has_value=False,
        )
        return
    s = derived.raw_projection_weight_sum(cfg)
    if abs(s - 1.0) > PROJECTION_WEIGHT_TOL:
        yield ConfigProblem(
            ("projection", "rings"),
            f"weights must sum to 1 within {PROJECTION_WEIGHT_TOL:g}; they sum to {s:.6g}",
            s,
        )
    fov = 0.5 * cfg.telescope.technical_fov_arcsec
    for i, ring in enumerate(derived.projection_rings(cfg)):
        if ring.radius_arcsec > fov:
            yield ConfigProblem(
                ("projection", "rings", i, "radius_arcsec"),
                f"outside the technical field (radius {fov:g}″)",
                ring.radius_arcsec,
            )


def _controller(loc: tuple, c: Controller) -> Iterator[ConfigProblem]:
    if isinstance(c, IIRFilter):
        if len(c.zeros) > len(c.poles):
            yield ConfigProblem(
                loc + ("zeros",),
                "more zeros than poles: the filter is not causal",
                list(c.zeros),
            )
        for j, p in enumerate(c.poles):
            if abs(p) > 1 + 1e-12:
                yield ConfigProblem(loc + ("poles", j), "pole outside the unit circle", p)


def _transfer(c: Controller):
    if isinstance(c, IIRFilter):
        return iir(c.gain, c.zeros, c.poles)
    return integrator(c.gain, c.leak)


def _sensitivity(
    loc: tuple, loop: Loop, c: Controller, tf, note: str = ""
) -> Iterator[ConfigProblem]:
    """ESO robustness: ‖S‖∞ < 2 for the controller ``tf`` (of ``c``) closing ``loop``."""
    s_inf = analysis.sensitivity_peak(tf, loop.delay_frames)
    limit = analysis.ESO_SENSITIVITY_LIMIT
    if s_inf < limit:
        return
    ok = analysis.robust_gain_intervals(tf, loop.delay_frames, limit)
    allowed = " or ".join(f"({lo:.4g}, {hi:.4g})" for lo, hi in ok) or "none"
    what = "the closed loop is unstable" if math.isinf(s_inf) else f"‖S‖∞ = {s_inf:.4g} ≥ {limit:g}"
    yield ConfigProblem(
        loc + ("gain",),
        f"{what} with {loop.delay_frames:g} frames of delay{note} (ESO robustness requires "
        f"‖S‖∞ < {limit:g}); gains meeting it: {allowed}; set "
        "loops.allow_sensitivity_violation: true to accept",
        c.gain,
    )


def _lo_multirate(cfg: SystemConfig) -> bool:
    """The LO WFSs run at different rates: the runner's complementary filter is on."""
    rates = sorted(w.frame_rate_hz for w in cfg.wfs if w.kind == "lo")
    return any(abs(b - a) > 1e-9 * b for a, b in zip(rates[:-1], rates[1:], strict=True))


def _loops(cfg: SystemConfig) -> Iterator[ConfigProblem]:
    cycle = 1.0 / cfg.loops.ho.rate_hz
    for name in ("lo", "ref"):
        loop = getattr(cfg.loops, name)
        if not is_multiple_or_submultiple(1.0 / loop.rate_hz, cycle):
            yield ConfigProblem(
                ("loops", name, "rate_hz"),
                f"loop period is not an integer multiple or sub-multiple of the HO cycle "
                f"({cycle * 1e3:g} ms)",
                loop.rate_hz,
            )
        elif name == "ref" and loop.rate_hz > cfg.loops.ho.rate_hz * (1 + RATE_RATIO_TOL):
            yield ConfigProblem(
                ("loops", name, "rate_hz"),
                f"faster than the HO loop: the Ref loop runs on the HO cycle "
                f"({cycle * 1e3:g} ms), so its period must be a whole number of HO cycles",
                loop.rate_hz,
            )
    for name in ("ho", "lo", "ref"):
        d = getattr(cfg.loops, name).delay_frames
        if d < 1.0:
            yield ConfigProblem(
                ("loops", name, "delay_frames"),
                "below one frame: a frame's command acts from the next frame on (d ≥ 1)",
                d,
            )
    yield from _controller(("loops", "ho", "controller"), cfg.loops.ho.controller)
    yield from _controller(("loops", "lo", "controller"), cfg.loops.lo.controller)
    yield from _controller(("loops", "lo", "focus_controller"), cfg.loops.lo.focus_controller)
    yield from _controller(("loops", "ref", "controller"), cfg.loops.ref.controller)
    if not cfg.loops.allow_sensitivity_violation:
        lo = cfg.loops.lo
        tt, note = _transfer(lo.controller), ""
        if _lo_multirate(cfg):  # the tip-tilt filter inside the complementary filter
            tt = complementary_equivalent(tt, lo.tracking_gain)
            note = (
                " inside the multirate complementary filter "
                f"(loops.lo.tracking_gain = {lo.tracking_gain:g})"
            )
        for loc, loop, c, tf, why in (
            (("loops", "ho", "controller"), cfg.loops.ho, cfg.loops.ho.controller, None, ""),
            (("loops", "lo", "controller"), lo, lo.controller, tt, note),
            (("loops", "lo", "focus_controller"), lo, lo.focus_controller, None, ""),
        ):
            # A controller that is not causal has already been refused above.
            if not any(True for _ in _controller(loc, c)):
                tf = _transfer(c) if tf is None else tf
                yield from _sensitivity(loc, loop, c, tf, why)


def _misregistration(cfg: SystemConfig) -> Iterator[ConfigProblem]:
    est = cfg.misregistration
    loc = ("misregistration",)
    if len(set(est.parameters)) != len(est.parameters) or not est.parameters:
        yield ConfigProblem(loc + ("parameters",), "give each parameter once", est.parameters)
    dms = {dm.name: dm for dm in cfg.dms}
    for name, modes in est.probe_modes.items():
        where = loc + ("probe_modes", name)
        dm = dms.get(name)
        if dm is None:
            yield ConfigProblem(where, f"no DM of that name; DMs: {sorted(dms)}", name)
            continue
        if len(modes) < 2 or len(set(modes)) != len(modes):
            yield ConfigProblem(where, "needs at least two distinct modes", modes)
        last = dm.first_mode + dm.n_modes - 1
        bad = [j for j in modes if not dm.first_mode <= j <= last]
        if bad:
            yield ConfigProblem(
                where,
                f"modes {bad} are outside {name}'s controlled modes {dm.first_mode}..{last}",
                modes,
            )
    if est.recentre_beyond_pitch >= est.capture_range_pitch:
        yield ConfigProblem(
            loc + ("recentre_beyond_pitch",),
            f"must be below capture_range_pitch ({est.capture_range_pitch})",
            est.recentre_beyond_pitch,
        )


def _validation(cfg: SystemConfig) -> Iterator[ConfigProblem]:
    v = cfg.validation
    if v.settle_frames is not None and v.settle_frames >= v.steps:
        yield ConfigProblem(
            ("validation", "settle_frames"), f"must be below steps ({v.steps})", v.settle_frames
        )
    names = {dm.name for dm in cfg.dms}
    for name in v.true_dm_misregistration:
        if name not in names:
            yield ConfigProblem(
                ("validation", "true_dm_misregistration", name),
                f"no DM of that name; DMs: {sorted(names)}",
                name,
            )
    wfs_names = {w.name for w in cfg.wfs}
    for name in v.true_wfs_pupil:
        if name not in wfs_names:
            yield ConfigProblem(
                ("validation", "true_wfs_pupil", name),
                f"no WFS of that name; WFSs: {sorted(wfs_names)}",
                name,
            )


def _schedule(cfg: SystemConfig) -> Iterator[ConfigProblem]:
    names = [dm.name for dm in cfg.dms]
    for i, name in enumerate(cfg.schedule.post_focal_dms or ()):
        if name not in names:
            yield ConfigProblem(
                ("schedule", "post_focal_dms", i), f"no DM of that name; DMs: {names}", name
            )


def _strictly_increasing(v) -> bool:
    return all(b > a for a, b in zip(v[:-1], v[1:], strict=False))


def _ncpa(cfg: SystemConfig) -> Iterator[ConfigProblem]:
    ncpa = cfg.ncpa
    loc = ("ncpa",)
    for name in ("elevation_nodes_deg", "sodium_altitude_nodes_m"):
        v = getattr(ncpa, name)
        if len(v) < 2 or not _strictly_increasing(v):
            yield ConfigProblem(
                loc + (name,), "must hold at least two strictly increasing values", list(v)
            )
    n = 360.0 / ncpa.derotation_step_deg
    if abs(n - round(n)) > 1e-9 or round(n) < 3:
        yield ConfigProblem(
            loc + ("derotation_step_deg",),
            "must divide 360° into at least 3 steps",
            ncpa.derotation_step_deg,
        )
    for what in ("lgs_terms", "ref_terms"):
        js = [t.noll for t in getattr(ncpa, what)]
        if len(set(js)) != len(js):
            yield ConfigProblem(loc + (what,), "each Noll index at most once", js)
        for i, j in enumerate(js):
            if j > ncpa.basis_max_noll:
                yield ConfigProblem(
                    loc + (what, i, "noll"),
                    f"must be ≤ basis_max_noll ({ncpa.basis_max_noll})",
                    j,
                )
    if (ncpa.lgs_table_path is None) != (ncpa.lgs_table_sha256 is None):
        yield ConfigProblem(
            loc + ("lgs_table_path",),
            "lgs_table_path and lgs_table_sha256 go together",
            ncpa.lgs_table_path,
        )
    if ncpa.lgs_table_path is not None and ncpa.lgs_terms:
        yield ConfigProblem(
            loc + ("lgs_table_path",),
            "give lgs_terms (a model) or lgs_table_path (a measured table), not both",
            ncpa.lgs_table_path,
        )
    mags = ncpa.ref_gain.r_magnitudes
    if len(mags) < 1 or not _strictly_increasing(mags):
        yield ConfigProblem(
            loc + ("ref_gain", "r_magnitudes"), "must be strictly increasing", list(mags)
        )


def _ngs_centroiding(cfg: SystemConfig) -> Iterator[ConfigProblem]:
    """Every CoG window names an NGS WFS and fits in its pixels and field stop; every NGS
    WFS band has a sky brightness."""
    c = cfg.ngs_centroiding
    sensors = {w.name: w for w in cfg.wfs}
    for name, n in c.window_pixels.items():
        loc = ("ngs_centroiding", "window_pixels", name)
        w = sensors.get(name)
        if w is None or w.kind == "lgs":
            known = sorted(v.name for v in cfg.wfs if v.kind != "lgs")
            yield ConfigProblem(loc, f"not an NGS WFS; NGS WFSs: {known}", n)
            continue
        most = min(w.pixels_per_subap, max(2, int(round(w.fov_arcsec / w.pixel_scale_arcsec))))
        if n > most:
            yield ConfigProblem(
                loc, f"larger than the subaperture's pixels / field stop ({most} px)", n
            )
    for w in cfg.wfs:
        if w.kind != "lgs" and w.band not in c.sky_mag_arcsec2:
            yield ConfigProblem(
                ("ngs_centroiding", "sky_mag_arcsec2"),
                f"no sky brightness for band {w.band} of {w.name}",
                sorted(c.sky_mag_arcsec2),
            )


CHECKS = (
    _atmosphere,
    _lgs,
    _ngs,
    _ngs_centroiding,
    _wfs,
    _modes,
    _projection,
    _loops,
    _misregistration,
    _validation,
    _schedule,
    _ncpa,
)


def physical_problems(cfg: SystemConfig) -> list[ConfigProblem]:
    """Every physical / cross-field problem of ``cfg`` (empty when it is consistent)."""
    out: list[ConfigProblem] = []
    for check in CHECKS:
        try:
            out.extend(check(cfg))
        except (ValueError, ZeroDivisionError, OverflowError) as exc:  # pragma: no cover
            out.append(ConfigProblem((), f"{check.__name__[1:]}: {exc}", has_value=False))
    if not math.isfinite(derived.airmass(cfg)):  # pragma: no cover - zenith < 80° enforced
        out.append(ConfigProblem(("atmosphere", "zenith_angle_deg"), "airmass is infinite"))
    return out
