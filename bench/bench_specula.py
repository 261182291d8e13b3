"""External closed loop: SPECULA driven by our exported interaction matrix (issue 16).

An 8 m SCAO system (bench/specula_scao.yaml: one on-axis 10×10 SH at 1650 nm, 4″ field,
one DM of 60 KL modes on a 0.8 m grid, seeing 0.7″, one 10 m/s layer) runs in SPECULA
1.1.0's own sensing and control chain — its diffractive ``SH``, its
``ShSubapCalibrator``, ``ShSlopec``, ``Modalrec``, ``Integrator`` and ``DM`` (our modal
basis loaded as its ``IFunc`` and ``M2C``) — twice:

* **ours**: the reconstructor is SPECULA's ``Intmat.generate_rec`` (pseudo-inverse) of our
  ``interaction`` product exported with ``store export --format specula``;
* **SPECULA's**: the same, of the interaction matrix SPECULA measures by push-pull
  (±50 nm per mode, its DM with ``sign = +1`` as its calibration files do).

Same turbulence (a frozen-flow von Kármán screen, the same for both runs), gain 0.4,
one frame of command latency, no detector noise. Figure: the residual wavefront error
(RMS of the pupil phase, piston removed, averaged over the frames after settling) of each
run, their ratio (acceptance ≤ 1.10), the open-loop error and wall times.

Needs specula (``make venv-specula``): ``.venv-specula/bin/python -m bench.run specula``.
Without it the benchmark reports itself skipped and writes nothing.
"""

from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import machine, write_result

CONFIG = Path(__file__).resolve().parent / "specula_scao.yaml"
FRAMES = int(__import__("os").environ.get("SPECULA_BENCH_FRAMES", "400"))
SETTLE = 100
GAIN = 0.4
PUSH_NM = 50.0


def _screen(n_rows: int, n_cols: int, pitch: float, r0: float, l0: float, seed: int):
    """Von Kármán OPD screen [nm] by FFT (r0 at 500 nm)."""
    rng = np.random.default_rng(seed)
    fy = np.fft.fftfreq(n_rows, pitch)[:, None]
    fx = np.fft.fftfreq(n_cols, pitch)[None, :]
    f2 = fx**2 + fy**2 + 1.0 / l0**2
    psd = 0.023 * r0 ** (-5.0 / 3.0) * f2 ** (-11.0 / 6.0)  # rad² m² at 500 nm
    psd[0, 0] = 0.0
    df = math.sqrt(1.0 / (n_rows * pitch) / (n_cols * pitch))
    noise = rng.standard_normal((n_rows, n_cols)) + 1j * rng.standard_normal((n_rows, n_cols))
    phase = np.real(np.fft.ifft2(noise * np.sqrt(psd) * df)) * n_rows * n_cols
    return phase * 500.0 / (2 * math.pi)  # nm of OPD


def main() -> dict:
    try:
        import specula
    except ImportError:
        return {"skipped": "specula not installed (make venv-specula)"}
    specula.init(-1, precision=0)
    from specula.base_value import BaseValue
    from specula.data_objects.electric_field import ElectricField
    from specula.data_objects.ifunc import IFunc
    from specula.data_objects.intmat import Intmat
    from specula.data_objects.m2c import M2C
    from specula.data_objects.pixels import Pixels
    from specula.data_objects.simul_params import SimulParams
    from specula.processing_objects.dm import DM
    from specula.processing_objects.integrator import Integrator
    from specula.processing_objects.modalrec import Modalrec
    from specula.processing_objects.sh import SH
    from specula.processing_objects.sh_slopec import ShSlopec
    from specula.processing_objects.sh_subap_calibrator import ShSubapCalibrator

    from morfeo_calib.config import load_config
    from morfeo_calib.modes.influence import GaussianInfluence
    from morfeo_calib.optics.pupil import PupilGeometry, pixel_centres
    from morfeo_calib.pipeline.build import elevation_nodes, plan, run_plan
    from morfeo_calib.pipeline.executors import make_executor
    from morfeo_calib.pipeline.registry import default_graph
    from morfeo_calib.products.export_specula import export_specula
    from morfeo_calib.products.store import Store

    cfg = load_config(CONFIG)
    tel, wfs, dm_cfg = cfg.telescope, cfg.wfs[0], cfg.dms[0]
    work = Path(tempfile.mkdtemp(prefix="bench_specula_"))
    t0 = time.perf_counter()
    store = Store(work / "store")
    items = plan(cfg, default_graph(), store, ["interaction"], elevation_nodes(cfg))
    run_plan(cfg, items, store, make_executor(workers=1))
    inter = store.entries("interaction")[0]
    basis = store.read(store.entries("modal_basis")[0].key)
    export_specula(store, [inter.key], work / "specula")
    t_ours_calib = time.perf_counter() - t0
    d_ours = Intmat.restore(
        str(work / "specula" / f"im/intmat_{inter.key[:12]}_{wfs.name}_{dm_cfg.name}.fits"),
        target_device_idx=-1,
    )

    # --- SPECULA's system: our pupil, our DM (IFs sampled on its pupil pixels, our M2C)
    npix = tel.pupil_samples
    pitch = tel.diameter_m / npix
    pupil = (
        PupilGeometry(tel.diameter_m, tel.obstruction_ratio, tel.n_spiders, tel.spider_width_m)
        .mask(npix)
        .astype(float)
    )
    x, y = pixel_centres(npix, tel.diameter_m)
    xy = np.stack(np.meshgrid(x, y), axis=-1)[pupil > 0]  # (pixel, xy), row = y
    pos = np.asarray(basis.datasets[f"{dm_cfg.name}/positions"].data)
    m2c = np.asarray(basis.datasets[f"{dm_cfg.name}/m2c"].data)
    g = GaussianInfluence(dm_cfg.pitch_m, dm_cfg.influence.coupling)
    ifs = g.values(xy[None, :, :] - pos[:, None, :])  # (actuator, pixel)
    sp = SimulParams(pixel_pupil=npix, pixel_pitch=pitch, time_step=1.0 / wfs.frame_rate_hz)

    def make_dm(sign):
        f = IFunc(ifunc=ifs, mask=pupil, target_device_idx=-1)
        dm = DM(
            sp,
            height=0.0,
            ifunc=f,
            m2c=M2C(m2c, target_device_idx=-1),
            sign=sign,
            target_device_idx=-1,
        )
        value = BaseValue(value=np.zeros(m2c.shape[1]), target_device_idx=-1)
        value.generation_time = 0
        dm.inputs["in_command"].set(value)
        dm.setup()
        return dm, value

    ef = ElectricField(npix, npix, pitch, S0=1, target_device_idx=-1)
    ef.A[:] = pupil
    sh = SH(
        wavelengthInNm=wfs.wavelength_nm,
        subap_wanted_fov=wfs.fov_arcsec,
        sensor_pxscale=wfs.pixel_scale_arcsec,
        subap_on_diameter=wfs.n_subap,
        subap_npx=wfs.pixels_per_subap,
        target_device_idx=-1,
    )
    sh.inputs["in_ef"].set(ef)
    clock = {"t": 0}

    def tick():
        clock["t"] += 1
        return clock["t"]

    def run(obj, t):
        assert obj.check_ready(t)
        obj.trigger()
        obj.post_trigger()

    t = tick()
    ef.generation_time = t
    sh.setup()
    run(sh, t)
    cal = ShSubapCalibrator(
        subap_on_diameter=wfs.n_subap,
        data_dir=str(work),
        energy_th=0.5,
        output_tag="subaps",
        target_device_idx=-1,
    )
    cal.inputs["in_i"].set(sh.outputs["out_i"])
    cal.setup()
    run(cal, t)
    slopec = ShSlopec(cal.subaps, target_device_idx=-1)
    pixels = Pixels(*sh.outputs["out_i"].i.shape, target_device_idx=-1)
    slopec.inputs["in_pixels"].set(pixels)
    slopec_ready = {"done": False}

    def measure(phase_nm):
        t = tick()
        ef.phaseInNm[:] = phase_nm
        ef.generation_time = t
        run(sh, t)
        pixels.pixels = sh.outputs["out_i"].i.copy()
        pixels.generation_time = t
        if not slopec_ready["done"]:
            slopec.setup()
            slopec_ready["done"] = True
        run(slopec, t)
        return slopec.outputs["out_slopes"], t

    def dm_phase(dm_and_value, command):
        dm, value = dm_and_value
        t = tick()
        value.value = np.asarray(command, dtype=float).copy()
        value.generation_time = t
        run(dm, t)
        return np.array(dm.outputs["out_layer"].phaseInNm)

    n_modes = m2c.shape[1]
    n_valid = int(np.count_nonzero(np.asarray(inter_valid(store, inter.key, wfs.name))))
    if cal.subaps.n_subaps != n_valid:
        raise RuntimeError(f"SPECULA finds {cal.subaps.n_subaps} valid subapertures, we {n_valid}")

    # --- SPECULA's own calibration: push-pull with its DM of sign +1
    t0 = time.perf_counter()
    dm_cal = make_dm(+1)
    im = np.zeros((2 * n_valid, n_modes))
    for k in range(n_modes):
        c = np.zeros(n_modes)
        c[k] = PUSH_NM
        sp_, _ = measure(dm_phase(dm_cal, c))
        plus = np.array(sp_.slopes)
        sm_, _ = measure(dm_phase(dm_cal, -c))
        im[:, k] = (plus - np.array(sm_.slopes)) / (2 * PUSH_NM)
    d_spec = Intmat(im, target_device_idx=-1)
    t_spec_calib = time.perf_counter() - t0

    # --- the turbulence, shared by both runs
    seeing = cfg.atmosphere.seeing_arcsec
    r0 = 0.98 * 500e-9 / (seeing * math.pi / 648000)
    v = cfg.atmosphere.wind_speed_m_s[0]
    shift_px = v / wfs.frame_rate_hz / pitch
    n_cols = int(npix + shift_px * FRAMES + 4)
    n_cols = 1 << math.ceil(math.log2(n_cols))
    screen = _screen(4 * npix, n_cols, pitch, r0, cfg.atmosphere.outer_scale_m, seed=16)

    def atm(k):
        off = k * shift_px
        i0 = int(off)
        frac = off - i0
        rows = slice(npix, 2 * npix)
        a = screen[rows, i0 : i0 + npix]
        b = screen[rows, i0 + 1 : i0 + 1 + npix]
        return (1 - frac) * a + frac * b

    on = pupil > 0

    def wfe(phase):
        p = phase[on]
        return float(np.sqrt(np.mean((p - p.mean()) ** 2)))

    def closed_loop(intmat):
        rec_mat = intmat.generate_rec()
        rec = Modalrec(recmat=rec_mat, target_device_idx=-1)
        integ = Integrator(int_gain=[GAIN] * n_modes, target_device_idx=-1)
        dm = make_dm(-1)
        command = np.zeros(n_modes)
        res, ol = [], []
        t_start = time.perf_counter()
        for k in range(FRAMES):
            a = atm(k)
            phase = a + dm_phase(dm, command)  # the command of the previous frame
            slopes, t = measure(phase)
            if k == 0:
                rec.inputs["in_slopes"].set(slopes)
                rec.setup()
                integ.inputs["delta_comm"].set(rec.modes)
                integ.setup()
            run(rec, t)
            rec.modes.generation_time = t
            run(integ, t)
            command = np.array(integ.out_comm.value)
            if not np.all(np.isfinite(command)):
                return math.inf, math.inf, math.inf, time.perf_counter() - t_start
            if k >= SETTLE:
                res.append(wfe(phase) ** 2)
                ol.append(wfe(a) ** 2)
        q = max(len(res) // 4, 1)
        growth = math.sqrt(np.mean(res[-q:]) / np.mean(res[:q]))  # last / first quarter
        return (
            float(np.sqrt(np.mean(res))),
            float(np.sqrt(np.mean(ol))),
            growth,
            time.perf_counter() - t_start,
        )

    wfe_ours, ol_nm, growth_ours, wall_ours = closed_loop(d_ours)
    wfe_spec, _, growth_spec, wall_spec = closed_loop(d_spec)
    rel = float(np.linalg.norm(d_ours.intmat - d_spec.intmat) / np.linalg.norm(d_spec.intmat))
    figures = {
        "system": "8 m SCAO, 10x10 SH at 1650 nm, 60 KL modes, seeing 0.7 arcsec, 10 m/s",
        "frames": FRAMES,
        "settle_frames": SETTLE,
        "gain": GAIN,
        "residual_nm_ours": wfe_ours,
        "residual_nm_specula": wfe_spec,
        "ratio": wfe_ours / wfe_spec,
        "open_loop_nm": ol_nm,
        "stable": bool(math.isfinite(wfe_ours) and growth_ours < 1.5),
        "residual_growth_ours": growth_ours,
        "residual_growth_specula": growth_spec,
        "intmat_relative_difference": rel,
        "wall_s": {
            "our_calibration": t_ours_calib,
            "specula_push_pull": t_spec_calib,
            "loop_ours": wall_ours,
            "loop_specula": wall_spec,
        },
        "machine": machine(),
    }
    write_result("specula", figures)
    return figures


def inter_valid(store, key: str, wfs_name: str) -> np.ndarray:
    return store.read(key).datasets[f"wfs/{wfs_name}/valid"].data
