"""Interaction-matrix benchmark: our closed form against SynIM, and the full MORFEO set.

Case (issue 4): a 68×68 Shack-Hartmann against a 69×69-actuator DM (pitch D/68, Fried
geometry, Gaussian IFs of coupling 0.3) on the full ELT pupil (38.5 m, obstruction 0.283,
six 0.5 m spiders), valid subapertures at 50 % illumination:

* on-axis: natural guide star, DM in the pupil, lenslets unrotated;
* off-axis: LGS1 of MORFEO (45″ at 30°, range 90 km × airmass at 30° zenith), DM
  conjugated at 600 m (M4), lenslets rotated by 6.2°.

SynIM 2.0.0 (``pip install synim==2.0.0``, a test-only peer) runs its default slope
method (``derivatives``) at 8 px per subaperture, single precision, CPU, on the same
sampled IFs; its DM cube does not fit in memory at once (~6 GB per copy), so it is fed
in chunks of actuators (``SYNIM_CHUNK``), which leaves its per-column work unchanged.
``synim_s`` is the time inside SynIM only (``synim_setup_s``, sampling its IF cube, is
reported apart), ``ours_s`` the whole of our computation from the valid map on
(boundary segments and the sparse matrix). Each timed step runs in a fresh interpreter
(:func:`bench.common.run_isolated`) for a clean peak RSS.
``python -m bench.run interaction``; results in ``bench/results/interaction.json``.

:func:`synim_interaction_matrix` is the documented mapping between the two codes (also
used by ``tests/peer/test_synim_interaction.py``).
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from bench.common import run_isolated, write_result

ROOT = Path(__file__).resolve().parents[1]
SYNIM_CHUNK = 400
ARCSEC = math.pi / (180.0 * 3600.0)
SYNIM_ARCSEC = 206265.0  # SynIM's own radian → arcsec factor


def synim_interaction_matrix(
    pupil,
    grid,
    valid: np.ndarray,
    positions: np.ndarray,
    influence,
    px_per_subap: int,
    theta: tuple[float, float] = (0.0, 0.0),
    source_range: float = math.inf,
    distance: float = 0.0,
    misregistration=None,
    chunk: int | None = None,
    compensate_centre: bool = True,
    timings: dict | None = None,
) -> np.ndarray:
    """SynIM's ``interaction_matrix`` for one of our geometries, in our units and order.

    Mapping (SynIM 2.0.0, ``specula_convention=False``, so arrays are (row = y, col = x),
    slopes x then y over ``idx_valid_sa`` given as our (row, col) pairs, row-major):

    * pupil mask: our :meth:`PupilGeometry.mask` at ``n_subap · px_per_subap`` pixels;
      DM cube: our IFs sampled at the centres of pixels of the same size [m of the DM
      plane], array centred on the optical axis, DM mask all ones;
    * lenslet rotation ρ → SynIM ``wfs_rotation = +ρ`` [deg] (SynIM rotates pupil and DM
      together with respect to the lenslets, i.e. the lenslets with respect to both);
    * our plane map ``q = S⁻¹R(−φ)(k p + θh − s)`` (cone ``k = 1 − h/H``, DM
      mis-registration shift ``s``, rotation ``φ``, magnification ``m``, ``S = 1 + m``)
      is SynIM's ``q = R(−rot)(k′ p + θ′h′)`` with ``dm_rotation = −φ`` [deg],
      ``k′ = k/(1 + m)`` from a source at ``H′`` (``H`` for an LGS, else 90 km) and a DM
      at ``h′ = H′(1 − k′)`` (``H′ = ∞``, ``h′ = h`` or 1 m when ``k′ = 1``), and a
      source direction ``θ′ = (θh − s)/((1 + m) h′)``; SynIM's polar angle is counted
      from its first array axis (rows = our y), hence ``atan2(θ′x, θ′y)``.
      Anamorphosis has no DM-side counterpart in SynIM and is refused;
    * SynIM rotates and zooms about the pixel point ``N/2`` instead of the array centre
      ``(N − 1)/2``: a translation of ``(I − M)·(½, ½)`` pixels of its input for a linear
      part ``M``. With ``compensate_centre`` the DM cube is sampled that much off-centre
      so that both codes describe the same geometry (the pupil mask is not compensated:
      for a WFS rotation of 6° its centre moves by 0.05 px);
    * SynIM slopes are ``mean(dφ/dpix)/pixel · 1e-9 · 206265 / (fov/2)`` (phase read in
      nm, slopes in units of half the field of view): multiplied back by
      ``(fov/2)/206265/1e-9`` they are radians per metre of command, as ours.

    ``timings``, if given, receives ``synim_s`` (time inside SynIM) and ``setup_s`` (time
    sampling the IF cube for it) [s].
    """
    import synim

    if synim.xp is None:
        synim.init(device_idx=-1, precision=1)
    import synim.synim as ssim

    from morfeo_calib.optics.misregistration import lenslet_to_plane
    from morfeo_calib.optics.pupil import pixel_centres

    mis = misregistration
    shift = np.zeros(2) if mis is None else np.array([mis.shift_x_m, mis.shift_y_m])
    mag = 0.0 if mis is None else mis.magnification
    rot = 0.0 if mis is None else mis.rotation_rad
    if mis is not None and (mis.anamorphosis_0 or mis.anamorphosis_45):
        raise ValueError("SynIM has no DM anamorphosis")
    k = 1.0 if math.isinf(source_range) else 1.0 - distance / source_range
    k_s = k / (1.0 + mag)
    if abs(k_s - 1.0) < 1e-15:
        h_s, big_h = (distance if distance > 0 else 1.0), math.inf
    else:
        big_h = source_range if math.isfinite(source_range) else 90e3
        h_s = big_h * (1.0 - k_s)
    th_s = (np.asarray(theta) * distance - shift) / ((1.0 + mag) * h_s)
    gs_pol = (float(np.hypot(*th_s)) / ARCSEC, math.degrees(math.atan2(th_s[0], th_s[1])))

    n_sub = grid.n
    npix = n_sub * px_per_subap
    pix = pupil.diameter / npix
    amap = lenslet_to_plane(grid, *theta, source_range, distance, mis)
    corners = np.array([[sx, sy] for sx in (-1, 1) for sy in (-1, 1)]) * 0.5 * pupil.diameter
    half = float(np.abs(amap(corners)).max()) + 3 * grid.pitch
    nd = 2 * math.ceil(half / pix) + npix % 2
    c, _ = pixel_centres(nd, nd * pix)
    delta = np.zeros(2)
    if compensate_centre:
        delta = 0.5 * (np.eye(2) - amap.a[::-1, ::-1]) @ np.ones(2)  # (row, col) pixels
    xs, ys = c - delta[1] * pix, c - delta[0] * pix
    ii, jj = np.nonzero(valid)
    fov = 2.0
    cols = range(0, len(positions), chunk or len(positions))
    out = []
    t_setup = t_synim = 0.0
    for a0 in cols:
        t0 = time.perf_counter()
        pos = positions[a0 : a0 + (chunk or len(positions))]
        cube = np.empty((nd, nd, len(pos)), dtype=np.float32)
        for i, y in enumerate(ys):
            d = np.stack(
                np.broadcast_arrays(xs[:, None] - pos[None, :, 0], y - pos[None, :, 1]), axis=-1
            )
            cube[i] = influence.values(d)
        t1 = time.perf_counter()
        im = ssim.interaction_matrix(
            pupil.diameter,
            pupil.mask(npix).astype(float),
            cube,
            np.ones((nd, nd)),
            h_s,
            -math.degrees(rot),
            n_sub,
            fov,
            gs_pol,
            big_h,
            math.degrees(grid.rotation),
            (0.0, 0.0),
            1.0,
            idx_valid_sa=np.column_stack([ii, jj]),
            specula_convention=False,
        )
        out.append(np.asarray(im, dtype=float))
        t_setup += t1 - t0
        t_synim += time.perf_counter() - t1
        del cube, im
    if timings is not None:
        timings.update(synim_s=t_synim, setup_s=t_setup)
    return np.concatenate(out, axis=1) * (0.5 * fov / SYNIM_ARCSEC) / 1e-9


def elt_case(off_axis: bool) -> dict:
    """Geometry of the benchmark case (module docstring)."""
    from morfeo_calib.modes.influence import GaussianInfluence
    from morfeo_calib.optics.pupil import PupilGeometry
    from morfeo_calib.sensors.lenslets import LensletGrid, valid_subapertures

    d = 38.5
    pupil = PupilGeometry(d, 0.283, 6, 0.5)
    grid = LensletGrid(68, d, math.radians(6.2) if off_axis else 0.0)
    pitch = d / 68
    c = (np.arange(69) - 34) * pitch
    xx, yy = np.meshgrid(c, c)
    case = dict(
        pupil=pupil,
        grid=grid,
        valid=valid_subapertures(grid, pupil),
        positions=np.column_stack([xx.ravel(), yy.ravel()]),
        influence=GaussianInfluence(pitch, 0.3),
    )
    if off_axis:
        r = 45.0 * ARCSEC
        case.update(
            theta=(r * math.cos(math.radians(30)), r * math.sin(math.radians(30))),
            source_range=90e3 / math.cos(math.radians(30)),
            distance=600.0,
        )
    else:
        case.update(theta=(0.0, 0.0), source_range=math.inf, distance=0.0)
    return case


def ours_matrix(case: dict):
    """Our zonal block (CSR) and its subaperture segments for a case."""
    from morfeo_calib.interaction.shack_hartmann import (
        subaperture_segments,
        zonal_interaction_matrix,
    )
    from morfeo_calib.optics.misregistration import lenslet_to_plane

    seg = subaperture_segments(case["grid"], case["pupil"], case["valid"])
    amap = lenslet_to_plane(case["grid"], *case["theta"], case["source_range"], case["distance"])
    return zonal_interaction_matrix(seg, amap, case["positions"], case["influence"]), seg, amap


def closed_form_accuracy(case: dict, d, seg, amap, n_subap: int = 60, order: int = 40) -> float:
    """Max |ours − 2-D Gauss–Legendre of the analytic gradient| / max |D| on lit subapertures."""
    g = case["influence"]
    pos = case["positions"]
    full = np.nonzero(seg.fully_lit)[0]
    pick = np.random.default_rng(0).choice(full, size=min(n_subap, len(full)), replace=False)
    xg, wg = np.polynomial.legendre.leggauss(order)
    t = 0.5 * (xg + 1.0) * case["grid"].pitch
    uu, vv = np.meshgrid(t, t)
    ww = np.outer(0.5 * wg, 0.5 * wg)
    dense = d[np.concatenate([pick, seg.n_valid + pick])].toarray()
    scale = np.abs(d).max()
    worst = 0.0
    for n, r in enumerate(pick):
        c0 = seg.centres[r] - 0.5 * case["grid"].pitch
        p = amap(np.stack([c0[0] + uu, c0[1] + vv], -1))
        near = np.nonzero(np.hypot(*(pos - p.mean((0, 1))).T) < 4 * g.pitch)[0]
        for a in near:
            q = p - pos[a]
            grad = (-2 * g.alpha * q * g.values(q)[..., None]) @ amap.a
            ref = np.einsum("ijk,ij->k", grad, ww)
            got = np.array([dense[n, a], dense[len(pick) + n, a]])
            worst = max(worst, float(np.abs(got - ref).max() / scale))
    return worst


_PRELUDE = f"""
import json, sys, time
sys.path.insert(0, {str(ROOT)!r})
from bench.common import peak_rss_mib
from bench import bench_interaction as b
"""


def _ours_code(off_axis: bool) -> str:
    return (
        _PRELUDE
        + f"""
case = b.elt_case({off_axis})
t0 = time.perf_counter()
d, seg, amap = b.ours_matrix(case)
t = time.perf_counter() - t0
rss = peak_rss_mib()  # before the dense copies below
import numpy as np
np.save(b.RESULTS_TMP / "ours_{int(off_axis)}.npy", d.toarray())
np.save(b.RESULTS_TMP / "full_{int(off_axis)}.npy", seg.fully_lit)
acc = b.closed_form_accuracy(case, d, seg, amap)
print(json.dumps(dict(s=t, rss=rss, nnz=int(d.nnz), shape=list(d.shape),
                      closed_form_max_rel_error=acc)))
"""
    )


def _synim_code(off_axis: bool, chunk: int) -> str:
    return (
        _PRELUDE
        + f"""
import numpy as np, synim
synim.init(device_idx=-1, precision=1)
case = b.elt_case({off_axis})
tm = {{}}
m = b.synim_interaction_matrix(case["pupil"], case["grid"], case["valid"], case["positions"],
        case["influence"], 8, case["theta"], case["source_range"], case["distance"],
        chunk={chunk}, timings=tm)
rss = peak_rss_mib()
np.save(b.RESULTS_TMP / "synim_{int(off_axis)}.npy", m)
print(json.dumps(dict(s=tm["synim_s"], setup_s=tm["setup_s"], rss=rss)))
"""
    )


def _full_set_code() -> str:
    return (
        _PRELUDE
        + """
from morfeo_calib.config.loader import load_config
from morfeo_calib.interaction.blocks import interaction_block, wfs_geometry
from morfeo_calib.modes.planes import modal_basis, plane_models
cfg = load_config(b.ROOT / "data" / "configs" / "morfeo.yaml")
t0 = time.perf_counter()
planes = plane_models(cfg)
tb = {}
bases = {}
for name, pm in planes.items():
    t1 = time.perf_counter()
    bases[name] = modal_basis(cfg, pm)
    tb[name] = time.perf_counter() - t1
t_bases = time.perf_counter() - t0
n_blocks = 0
slopes = 0
t2 = time.perf_counter()
for w in cfg.wfs:
    geom = wfs_geometry(cfg, w.name)
    slopes += geom.n_slopes
    for name, pm in planes.items():
        blk = interaction_block(cfg, geom, pm, m2c=bases[name])
        n_blocks += 1
        del blk
t_blocks = time.perf_counter() - t2
print(json.dumps(dict(s=time.perf_counter() - t0, bases_s=t_bases, blocks_s=t_blocks,
                      bases_per_plane_s=tb, n_blocks=n_blocks, n_slopes=slopes,
                      modes={k: v.m2c.shape[1] for k, v in bases.items()},
                      rss=peak_rss_mib())))
"""
    )


RESULTS_TMP = ROOT / "bench" / "results" / "interaction.tmp"


def _compare(off_axis: bool) -> dict:
    ours = np.load(RESULTS_TMP / f"ours_{int(off_axis)}.npy")
    syn = np.load(RESULTS_TMP / f"synim_{int(off_axis)}.npy")
    full = np.load(RESULTS_TMP / f"full_{int(off_axis)}.npy")
    rows = np.concatenate([full, full])

    def rel(a, b):
        return float(np.linalg.norm(a - b) / np.linalg.norm(b))

    return {
        "vs_synim_rel_frobenius": rel(ours, syn),
        "vs_synim_rel_frobenius_fully_lit": rel(ours[rows], syn[rows]),
    }


def _compare_code(off_axis: bool) -> str:
    return (
        _PRELUDE
        + f"""
print(json.dumps(b._compare({off_axis})))
"""
    )


def main() -> dict:
    # The parent never holds the matrices: ``ru_maxrss`` is inherited through fork/exec on
    # Linux, so a large parent would inflate the children's peak-RSS figures.
    RESULTS_TMP.mkdir(parents=True, exist_ok=True)
    cases = {}
    for off_axis in (False, True):
        ours = run_isolated(_ours_code(off_axis))
        syn = run_isolated(_synim_code(off_axis, SYNIM_CHUNK))
        cmp = run_isolated(_compare_code(off_axis))
        cases["off_axis" if off_axis else "on_axis"] = {
            "ours_s": ours["s"],
            "synim_s": syn["s"],
            "speedup": syn["s"] / ours["s"],
            "synim_setup_s": syn["setup_s"],
            "ours_peak_rss_mib": ours["rss"],
            "synim_peak_rss_mib": syn["rss"],
            "nnz": ours["nnz"],
            "shape": ours["shape"],
            "closed_form_max_rel_error": ours["closed_form_max_rel_error"],
            **cmp,
        }
    for f in RESULTS_TMP.glob("*.npy"):
        f.unlink()
    RESULTS_TMP.rmdir()
    full = run_isolated(_full_set_code(), timeout=7200)
    on, off = cases["on_axis"], cases["off_axis"]
    figures = {
        "case": "68x68 SH vs 69x69 DM, ELT pupil 38.5 m, obstruction 0.283, 6 spiders 0.5 m",
        "synim": {
            "version": "2.0.0",
            "method": "derivatives",
            "px_per_subap": 8,
            "precision": "float32",
            "actuator_chunk": SYNIM_CHUNK,
        },
        "ours_s": on["ours_s"] + off["ours_s"],
        "synim_s": on["synim_s"] + off["synim_s"],
        "speedup": (on["synim_s"] + off["synim_s"]) / (on["ours_s"] + off["ours_s"]),
        "ours_peak_rss_mib": max(on["ours_peak_rss_mib"], off["ours_peak_rss_mib"]),
        "synim_peak_rss_mib": max(on["synim_peak_rss_mib"], off["synim_peak_rss_mib"]),
        "closed_form_max_rel_error": max(
            on["closed_form_max_rel_error"], off["closed_form_max_rel_error"]
        ),
        "cases": cases,
        "full_set_s": full["s"],
        "full_set_peak_rss_mib": full["rss"],
        "full_set": full,
    }
    write_result("interaction", figures)
    return figures


if __name__ == "__main__":  # pragma: no cover
    json.dump(main(), sys.stdout, indent=2)
