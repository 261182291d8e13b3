"""A night's update timeline: which HO, LO and Ref node is in use when.

Nodes sit on fixed grids, the same for every target and night so that their products are
reused: HO nodes on elevation, ``h_k = 90° − k·Δh`` (with ``pfdm_rotation_deg`` following
from ``h_k``); LO and Ref nodes on the field rotation (the parallactic angle),
``ρ_k = k·Δρ`` with ``Δρ = 360°/N``: the grid closes on the circle, node ``k`` is node
``k mod N`` (its index in ``[0, N)``), stored wrapped into (−180°, 180°] — so a node is
named by the angle alone, whichever turn the unwrapped angle of a night is on (a target
transiting north of the zenith swings through 180°; a plan started before and one started
after transit name the same nodes). At each instant the nearest node is in use, so the
geometry is never more than half a spacing from its node; the spacings are those of
:mod:`morfeo_calib.schedule.intervals` (HO floored to 0.001°; LO/Ref the largest 360°/N
not above the allowed one) or the configured ``schedule.*_node_step_deg``, which may not
be coarser (and, for LO/Ref, must divide 360°).

Near the zenith the field rotation rate grows without bound. The time sampling
(``schedule.time_step_s``) is refined by halving wherever the field rotation moves by more
than half a node spacing between samples, down to :data:`MIN_REFINED_STEP_S`, so that
every node the rotation passes is listed with its interpolated switch times (the
half-spacing promise kept). Where even that sampling moves by more than half a spacing
(within a few arcminutes of the zenith) the plan lists the interval in
``NightPlan.unresolved_s``: a degraded mode in which the nodes are switched as fast as
listed, possibly faster than the RTC can load them — a person decides (the ELT's own
zenith-avoidance limit applies there). Plan times are rounded to the nearest second.

The night of ``DATE`` runs from local noon (mean solar time at the site's longitude) on
``DATE`` to local noon the next day; it is dark while the Sun is below
``schedule.sun_elevation_deg``. A timeline covers the dark part of it (optionally cut to
``start``/``end``) where the target is above ``schedule.min_elevation_deg``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from morfeo_calib.config.models import SystemConfig
from morfeo_calib.errors import MorfeoError
from morfeo_calib.schedule import geometry as g
from morfeo_calib.schedule import intervals as iv
from morfeo_calib.schedule.conditions import FIELD_ROTATION, PFDM_ROTATION

LOOPS = ("ho", "lo", "ref")
#: Sun sampling for the darkness window [s] (boundaries interpolated).
SUN_SAMPLE_S = 120.0
#: How far ahead ``next_switch`` looks for the end of the current node [s].
LOOKAHEAD_S = 12 * 3600.0
NODE_DECIMALS = 6
#: Finest time step of the refined sampling near the zenith [s].
MIN_REFINED_STEP_S = 0.01


@dataclass(frozen=True)
class NodeGrids:
    """Node spacings [deg]: HO in elevation, LO and Ref in field rotation (``None``: no
    Ref WFS), and the plane whose threshold binds the HO spacing."""

    ho_step_deg: float
    lo_step_deg: float
    ref_step_deg: float | None
    ho_binding_plane: str
    ho_allowed_deg: float
    lo_allowed_deg: float
    ref_allowed_deg: float | None

    def nodes_per_turn(self, loop: str) -> int:
        """``N`` of a field-rotation grid (``Δρ = 360°/N``)."""
        step = self.lo_step_deg if loop == "lo" else self.ref_step_deg
        if loop == "ho" or step is None:
            raise ValueError(f"loop {loop!r} has no field-rotation grid")
        return int(round(360.0 / step))


def _floor3(x: float) -> float:
    return math.floor(x * 1000.0 + 1e-9) / 1000.0


def _pick(configured: float | None, allowed: float, field_name: str, why: str) -> float:
    if configured is None:
        return _floor3(allowed)
    if configured > allowed * (1.0 + 1e-9):
        raise MorfeoError(
            f"schedule.{field_name} = {configured:g}° is coarser than the {allowed:.4f}° "
            f"the threshold allows ({why})"
        )
    return float(configured)


def _pick_turn(configured: float | None, allowed: float, field_name: str, why: str) -> float:
    """A field-rotation spacing closing on 360°: the largest ``360°/N`` not above
    ``allowed``, or the configured one (refused when coarser or when 360° is not a whole
    number of it)."""
    if configured is None:
        return 360.0 / math.ceil(360.0 / allowed - 1e-9)
    step = _pick(configured, allowed, field_name, why)
    n = round(360.0 / step)
    if n < 1 or abs(n * step - 360.0) > 1e-6:
        fine = 360.0 / math.ceil(360.0 / step - 1e-9)
        raise MorfeoError(
            f"schedule.{field_name} = {step:g}° does not divide 360°: the field-rotation "
            f"grid must close on the circle (e.g. {fine:.6g}° = 360°/{round(360 / fine)})"
        )
    return 360.0 / n


def node_grids(cfg: SystemConfig) -> NodeGrids:
    """The node spacings, checked against the thresholds (a coarser grid is refused)."""
    sch = cfg.schedule
    ho, plane = iv.ho_allowed_step(cfg)
    ho_deg = math.degrees(ho)
    lo_deg = math.degrees(iv.lo_angle(cfg))
    ref = iv.ref_angle(cfg)
    ref_deg = None if ref is None else math.degrees(ref)
    ho_why = (
        f"{sch.ho_threshold_pitch:g} pitch on {plane} down to {sch.min_elevation_deg:g}° elevation"
    )
    return NodeGrids(
        ho_step_deg=_pick(sch.ho_node_step_deg, ho_deg, "ho_node_step_deg", ho_why),
        lo_step_deg=_pick_turn(
            sch.lo_node_step_deg, lo_deg, "lo_node_step_deg", f"{sch.lo_tilt_error:g} tip-tilt"
        ),
        ref_step_deg=None
        if ref_deg is None
        else _pick_turn(
            sch.ref_node_step_deg,
            ref_deg,
            "ref_node_step_deg",
            f"{sch.ref_threshold_subap:g} Ref subaperture at the edge",
        ),
        ho_binding_plane=plane,
        ho_allowed_deg=ho_deg,
        lo_allowed_deg=lo_deg,
        ref_allowed_deg=ref_deg,
    )


def _wrap_deg(x: float) -> float:
    w = math.fmod(x, 360.0)
    if w <= -180.0:
        w += 360.0
    elif w > 180.0:
        w -= 360.0
    return w


def node_conditions(cfg: SystemConfig, grids: NodeGrids, loop: str, index: int) -> dict:
    """The product conditions of node ``index`` of ``loop``."""
    if loop == "ho":
        el = 90.0 - index * grids.ho_step_deg
        pf = math.degrees(
            g.pfdm_rotation_rad(
                math.radians(el),
                math.radians(cfg.schedule.pfdm_reference_elevation_deg),
                cfg.schedule.nasmyth_sign,
            )
        )
        return {"elevation_deg": round(el, NODE_DECIMALS), PFDM_ROTATION: round(pf, NODE_DECIMALS)}
    step = grids.lo_step_deg if loop == "lo" else grids.ref_step_deg
    if step is None:
        raise ValueError(f"loop {loop!r} has no nodes: the configuration has no Ref WFS")
    k = canonical_index(grids, loop, index)
    return {FIELD_ROTATION: round(_wrap_deg(k * step), NODE_DECIMALS)}


def canonical_index(grids: NodeGrids, loop: str, index: int) -> int:
    """A node's name: HO ``index`` itself; LO/Ref ``index mod N`` (the closed grid)."""
    return index if loop == "ho" else index % grids.nodes_per_turn(loop)


def node_coordinate(track: g.Track, grids: NodeGrids, loop: str) -> np.ndarray:
    """The continuous node coordinate of each sample (node ``k`` is nearest at ``k``)."""
    if loop == "ho":
        return (90.0 - np.degrees(track.elevation)) / grids.ho_step_deg
    step = grids.lo_step_deg if loop == "lo" else grids.ref_step_deg
    return np.degrees(np.unwrap(track.parallactic)) / step


@dataclass(frozen=True)
class Segment:
    """Node ``index`` of ``loop`` is in use over ``[start_s, end_s)`` (seconds from t0)."""

    loop: str
    index: int
    conditions: dict[str, Any]
    start_s: float
    end_s: float


def segments(seconds: np.ndarray, x: np.ndarray) -> list[tuple[int, float, float]]:
    """``(index, start, end)`` runs of the nearest integer of ``x`` sampled at ``seconds``,
    the switch times interpolated linearly at the half-integer crossings."""
    out = []
    k = int(np.round(x[0]))
    start = float(seconds[0])
    idx = np.round(x).astype(int)
    for i in np.flatnonzero(np.diff(idx)):
        x0, x1, t0, t1 = x[i], x[i + 1], seconds[i], seconds[i + 1]
        step = 1 if x1 > x0 else -1
        while k != idx[i + 1]:
            b = k + 0.5 * step
            t = float(t0 + (b - x0) / (x1 - x0) * (t1 - t0))
            out.append((k, start, t))
            k += step
            start = t
    out.append((k, start, float(seconds[-1])))
    return out


def refined_seconds(angle, seconds: np.ndarray, period: float, max_step: float = 0.5):
    """``(seconds, x, unresolved)``: a periodic node coordinate sampled finely enough.

    ``angle(seconds)`` gives the coordinate modulo ``period`` (a field rotation in node
    spacings, ``period`` the nodes per turn); ``x`` is it unwrapped over the merged
    sampling, which is refined by halving wherever ``x`` moves by more than ``max_step``
    between neighbours, down to :data:`MIN_REFINED_STEP_S`. ``unresolved``: the merged
    ``(start, end)`` intervals that still move faster."""
    sec = np.asarray(seconds, float)
    raw = np.asarray(angle(sec), float)
    x = np.unwrap(raw, period=period)
    while True:
        d = np.diff(sec)
        fast = (np.abs(np.diff(x)) > max_step) & (d > 2 * MIN_REFINED_STEP_S)
        if not fast.any():
            break
        mids = 0.5 * (sec[:-1][fast] + sec[1:][fast])
        order = np.argsort(np.concatenate([sec, mids]), kind="stable")
        sec = np.concatenate([sec, mids])[order]
        raw = np.concatenate([raw, np.asarray(angle(mids), float)])[order]
        x = np.unwrap(raw, period=period)
    unresolved: list[tuple[float, float]] = []
    for i in np.flatnonzero(np.abs(np.diff(x)) > max_step):
        a, b = float(sec[i]), float(sec[i + 1])
        if unresolved and a <= unresolved[-1][1]:
            unresolved[-1] = (unresolved[-1][0], b)
        else:
            unresolved.append((a, b))
    return sec, x, unresolved


@dataclass
class NightPlan:
    target: g.Target
    t0: Any  # astropy Time: origin of every ``*_s``
    dark_s: tuple[float, float]
    window_s: tuple[float, float]
    grids: NodeGrids
    spans_s: list[tuple[float, float]]
    segments: list[Segment] = field(default_factory=list)
    #: intervals where the field rotation outruns even the refined sampling (zenith)
    unresolved_s: list[tuple[float, float]] = field(default_factory=list)

    def nodes(self, loop: str) -> list[dict[str, Any]]:
        """The distinct nodes of ``loop`` in order of first use."""
        seen, out = set(), []
        for s in self.segments:
            if s.loop == loop and s.index not in seen:
                seen.add(s.index)
                out.append(s.conditions)
        return out


def _parse_time(text: str, what: str):
    from astropy.time import Time

    try:
        return Time(text, scale="utc")
    except ValueError:
        raise MorfeoError(
            f"{what} must be a UTC ISO time such as 2026-12-17T03:00 (got {text!r})"
        ) from None


def night_origin(site: g.SiteLocation, date: str):
    """Local noon on ``date`` (UTC ``Time``) at the site's longitude."""
    import re

    import astropy.units as u
    from astropy.time import Time

    bad = MorfeoError(f"--night must be a date YYYY-MM-DD (got {date!r})")
    if not re.fullmatch(r"\d{4}-\d{2}-\d{2}", date.strip()):
        raise bad
    try:
        day = Time(date.strip() + "T00:00:00", scale="utc")
    except ValueError:
        raise bad from None
    return day + (12.0 - math.degrees(site.longitude) / 15.0) * u.hour


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Inclusive index runs where ``mask`` is true."""
    d = np.diff(np.concatenate([[0], mask.astype(int), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1, strict=True))


def _crossing(t, y, i, j, level):
    """Time where ``y`` crosses ``level`` between samples ``i`` and ``j`` (linear)."""
    if y[j] == y[i]:
        return float(t[i])
    return float(t[i] + (level - y[i]) / (y[j] - y[i]) * (t[j] - t[i]))


def dark_span(cfg: SystemConfig, site: g.SiteLocation, t0) -> tuple[float, float]:
    """Seconds from ``t0`` (local noon) of the longest dark interval of the 24 h night."""
    sec = np.arange(0.0, 86400.0 + SUN_SAMPLE_S, SUN_SAMPLE_S)
    sun = np.degrees(g.sun_elevation(site, t0, sec))
    limit = cfg.schedule.sun_elevation_deg
    runs = _runs(sun < limit)
    if not runs:
        raise MorfeoError(
            f"no darkness that night: the Sun stays above {limit:g}° "
            f"(schedule.sun_elevation_deg) at latitude {cfg.site.latitude_deg:g}° "
            f"(lowest {sun.min():.1f}°)"
        )
    i, j = max(runs, key=lambda r: r[1] - r[0])
    a = sec[i] if i == 0 else _crossing(sec, sun, i - 1, i, limit)
    b = sec[j] if j == len(sec) - 1 else _crossing(sec, sun, j, j + 1, limit)
    return float(a), float(b)


def night_plan(
    cfg: SystemConfig,
    target: g.Target,
    date: str,
    start: str | None = None,
    end: str | None = None,
) -> NightPlan:
    """The HO/LO/Ref timeline of ``target`` over the dark part of the night of ``date``."""
    grids = node_grids(cfg)
    site = g.SiteLocation.from_config(cfg.site)
    t0 = night_origin(site, date)
    dark = dark_span(cfg, site, t0)
    lo_s, hi_s = dark
    if start is not None:
        lo_s = max(lo_s, float((_parse_time(start, "--start") - t0).sec))
    if end is not None:
        hi_s = min(hi_s, float((_parse_time(end, "--end") - t0).sec))
    if start is not None and end is not None:
        if _parse_time(end, "--end") <= _parse_time(start, "--start"):
            raise MorfeoError(f"--end {end} is not after --start {start}")
    if hi_s <= lo_s:
        raise MorfeoError(
            f"the interval asked for lies outside the night's darkness "
            f"({(t0 + dark[0] * _sec()).isot[:19]} – {(t0 + dark[1] * _sec()).isot[:19]} UTC)"
        )
    step = cfg.schedule.time_step_s
    sec = np.arange(lo_s, hi_s, step)
    sec = np.append(sec, hi_s) if sec[-1] < hi_s else sec
    tr = g.track(target, site, t0, sec, cfg.schedule.nasmyth_sign)
    up = np.degrees(tr.elevation) >= cfg.schedule.min_elevation_deg
    runs = _runs(up)
    if not runs:
        raise MorfeoError(
            f"target (RA {math.degrees(target.ra):g}°, Dec {math.degrees(target.dec):g}°) never "
            f"rises above {cfg.schedule.min_elevation_deg:g}° (schedule.min_elevation_deg) that "
            f"night (highest {np.degrees(tr.elevation).max():.1f}°)"
        )
    out = NightPlan(target, t0, dark, (lo_s, hi_s), grids, [])
    for i, j in runs:
        sl = slice(i, j + 1)
        part = g.Track(
            t0,
            *(getattr(tr, f)[sl] for f in g.Track.__dataclass_fields__ if f != "t0"),
        )
        out.spans_s.append((float(sec[i]), float(sec[j])))
        for loop in LOOPS:
            if loop == "ref" and grids.ref_step_deg is None:
                continue
            seconds, x, fast = _loop_coordinate(cfg, target, site, t0, part, grids, loop)
            out.unresolved_s += fast
            for k, a, b in segments(seconds, x):
                out.segments.append(_segment(cfg, grids, loop, k, a, b))
    out.segments.sort(key=lambda s: (s.start_s, LOOPS.index(s.loop)))
    out.unresolved_s = sorted(set(out.unresolved_s))
    return out


def _segment(cfg, grids: NodeGrids, loop: str, k: int, a: float, b: float) -> Segment:
    k = canonical_index(grids, loop, k)
    return Segment(loop, k, node_conditions(cfg, grids, loop, k), a, b)


def _loop_coordinate(cfg, target, site, t0, part: g.Track, grids: NodeGrids, loop: str):
    """``(seconds, x, unresolved)`` of ``loop``'s node coordinate over the track ``part``
    (LO/Ref: sampling refined near the zenith, :func:`refined_seconds`)."""
    if loop == "ho":
        return part.seconds, node_coordinate(part, grids, loop), []
    step = grids.lo_step_deg if loop == "lo" else grids.ref_step_deg
    n = grids.nodes_per_turn(loop)

    def angle(sec: np.ndarray) -> np.ndarray:
        tr = g.track(target, site, t0, sec, cfg.schedule.nasmyth_sign)
        return np.degrees(tr.parallactic) / step

    sec, x, fast = refined_seconds(angle, part.seconds, float(n))
    return sec, x, fast


def _sec():
    import astropy.units as u

    return u.s


def current_nodes(cfg: SystemConfig, target: g.Target, when: str) -> tuple[Any, list[Segment]]:
    """The node of each loop in use at ``when`` (UTC ISO) and when each stops being the
    nearest one (``end_s``, seconds from ``when``; ``inf`` if not within 12 h). Refused
    (``MorfeoError``) when the target is below the horizon limit or it is not dark."""
    grids = node_grids(cfg)
    site = g.SiteLocation.from_config(cfg.site)
    t = _parse_time(when, "--time")
    sec = np.arange(0.0, LOOKAHEAD_S + cfg.schedule.time_step_s, cfg.schedule.time_step_s)
    tr = g.track(target, site, t, sec, cfg.schedule.nasmyth_sign)
    el0 = math.degrees(tr.elevation[0])
    if el0 < cfg.schedule.min_elevation_deg:
        raise MorfeoError(
            f"at {when} the target is at {el0:.2f}° elevation, below the horizon limit "
            f"{cfg.schedule.min_elevation_deg:g}° (schedule.min_elevation_deg)"
        )
    sun = math.degrees(float(g.sun_elevation(site, t, np.zeros(1))[0]))
    if sun >= cfg.schedule.sun_elevation_deg:
        raise MorfeoError(
            f"at {when} it is not dark: the Sun is at {sun:.1f}° elevation, above "
            f"{cfg.schedule.sun_elevation_deg:g}° (schedule.sun_elevation_deg)"
        )
    out = []
    for loop in LOOPS:
        if loop == "ref" and grids.ref_step_deg is None:
            continue
        seconds, x, _ = _loop_coordinate(cfg, target, site, t, tr, grids, loop)
        k, a, b = segments(seconds, x)[0]
        b = math.inf if b >= seconds[-1] else b
        out.append(_segment(cfg, grids, loop, k, a, b))
    return t, out
