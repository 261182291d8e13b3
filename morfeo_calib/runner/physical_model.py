"""The runner's independent physical model, assembled from a configuration.

:class:`PhysicalModel` owns the frozen-flow screens of every turbulent layer, every WFS
of the configuration (:mod:`morfeo_calib.runner.sh_model`, noise in
:mod:`morfeo_calib.runner.sh_noise`), the DMs with their *true*
placement (:mod:`morfeo_calib.runner.propagation`) and the science directions
(:mod:`morfeo_calib.runner.science`). It never touches an interaction matrix: slopes
come from the phase, through the runner's own geometry.

Sampling (``RunnerOptions``): the runner's pupil pixel is ``D/(oversampling ·
pupil_samples)`` (oversampling 2 by default: 0.05 m for mini, twice finer than the
interaction model's pupil). Each WFS samples its valid subapertures on a lenslet-aligned
sub-grid close to that pixel (16 × 16 per 0.8 m subaperture for mini); the layer screens
have that pixel; science metrics are evaluated on the configuration's own pupil grid
(``science_samples``, 80 × 80 for mini), which is enough to estimate a pupil-averaged
WFE without bias from screens that keep the finer pixel.

Cost: every operator is linear and precomputed. Per layer, a sparse matrix maps the
layer's window OPD to all WFS slopes at once (slope operator ∘ bilinear interpolation,
cone included) and another to all science points; the DMs map to slopes through a dense
(n_slopes, n_actuators) matrix (exact influence functions at the WFS samples) and to
science points through a DM-frame grid (:class:`DMGridSampler`). One step is: shift the
screens (a bilinear stencil on each window), a few sparse mat-vecs, small dense
products, and the noise draws.

Commands are the actuator strokes of all DMs concatenated in configuration order, in
metres of OPD (``command_slices``); slopes are all WFS concatenated in configuration
order (``slope_slices``). The DM OPD adds to the atmosphere's (see ``propagation``).
Time ``t`` runs over ``[0, duration_s]``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from morfeo_calib.config import derived
from morfeo_calib.config.models import SystemConfig
from morfeo_calib.runner.grid import bounding_grid
from morfeo_calib.runner.phase_screens import (
    FrozenFlowScreen,
    atmosphere_layers,
    reference_wavelength_m,
    screen_pixel_m,
)
from morfeo_calib.runner.propagation import (
    AffineMap,
    DMGridSampler,
    GaussianDM,
    Misregistration,
    config_dms,
    pupil_to_plane,
)
from morfeo_calib.runner.science import (
    K_BAND_M,
    ScienceDirections,
    SciencePupil,
    ScienceResult,
    science_directions,
)
from morfeo_calib.runner.sh_model import ShackHartmannWFS, TruePupilImage, subaperture_sampling
from morfeo_calib.runner.sh_noise import wfs_noise_model
from morfeo_calib.units import ARCSEC


@dataclass(frozen=True)
class RunnerOptions:
    """Choices of the runner's physical model (module docstring).

    ``dm_misregistration`` is the true placement of each DM (by name) for every source;
    ``wfs_dm_misregistration[(wfs, dm)]`` adds a further placement error of that DM as
    seen by that WFS only (applied after the DM's own). ``spot_fwhm_arcsec`` overrides
    the intrinsic spot FWHM of named WFSs. ``wfs_pupil`` is the true pupil image on the
    lenslets of named WFSs (:class:`~morfeo_calib.runner.sh_model.TruePupilImage`); a WFS
    not named takes ``validation.true_wfs_pupil``, else its configured registration.
    ``atmosphere=False`` builds the sensors and DMs only (no layers, no screens, and the
    dense DM interaction only when read): a calibration model, e.g. the finer sampling of
    the gate's DM interaction check, at a fraction of a loop model's memory.
    """

    oversampling: int = 2
    science_samples: int | None = None
    slope_frame: str = "lenslet"
    field_step_arcsec: float = 20.0
    duration_s: float = 2.0
    subharmonic_levels: int = 3
    noise: bool = True
    science_wavelength_m: float = K_BAND_M
    spot_fwhm_arcsec: dict[str, float] = field(default_factory=dict)
    dm_misregistration: dict[str, Misregistration] = field(default_factory=dict)
    wfs_dm_misregistration: dict[tuple[str, str], Misregistration] = field(default_factory=dict)
    wfs_pupil: dict[str, TruePupilImage] = field(default_factory=dict)
    atmosphere: bool = True


@dataclass(frozen=True, eq=False)
class StepOutput:
    """One step: all WFS frames (noisy, biased, inhibited as set) and science metrics."""

    slopes: np.ndarray
    science: ScienceResult | None


#: Bytes per screen pixel: the kept OPD buffer (float64) …
_SCREEN_BYTES_KEPT = 8
#: … and the transient of generating one (complex spectrum, its transform, the phase).
_SCREEN_BYTES_TRANSIENT = 40
#: Stencil points per buffer side of the extrusion operators (two full columns and the
#: sparse ones, :func:`~morfeo_calib.runner.screen_extension.stencil`), for the estimate.
_STENCIL_PER_SIDE = 4


def screen_memory_bytes(layers, windows) -> tuple[int, list[int]]:
    """Estimated bytes of the frozen-flow screens of ``layers`` over ``windows`` (their
    buffers, the largest generation transient and the extrusion operators per distinct
    buffer side), and the sides [px]. Independent of the run length."""
    sides = [FrozenFlowScreen.side(ly, w) for ly, w in zip(layers, windows, strict=True)]
    if not sides:
        return 0, sides
    ops = sum(8 * n * (_STENCIL_PER_SIDE * n + n) for n in set(sides))
    need = (
        _SCREEN_BYTES_KEPT * sum(n * n for n in sides)
        + _SCREEN_BYTES_TRANSIENT * max(n * n for n in sides)
        + ops
    )
    return need, sides


def check_screen_memory(cfg: SystemConfig, layers, windows) -> None:
    """Refuse (MorfeoError, exit 2) a model whose frozen-flow screens would exceed the
    memory budget (``compute.memory_limit_gib``, default the machine's available
    memory), before any is generated. The screens are fixed buffers extruded by the
    wind (:class:`~morfeo_calib.runner.phase_screens.FrozenFlowScreen`): their size
    depends on the layer windows (the field and the pixel), not on the run length."""
    from morfeo_calib.errors import MorfeoError
    from morfeo_calib.pipeline.build import memory_limit_bytes

    limit, source = memory_limit_bytes(cfg)
    if limit is None or not layers:
        return
    need, sides = screen_memory_bytes(layers, windows)
    if need > limit:
        k = int(np.argmax(sides))
        raise MorfeoError(
            f"the runner's phase screens need ≈ {need / 2**30:.3g} GiB (largest: layer "
            f"at {layers[k].distance_m:g} m, {sides[k]}×{sides[k]} px), more than the "
            f"memory budget of {limit / 2**30:.3g} GiB ({source}); use a coarser "
            "validation.oversampling"
        )


def csr_bytes(m: sp.csr_matrix) -> int:
    """Bytes held by a CSR matrix (values, column indices, row pointers)."""
    return int(m.data.nbytes + m.indices.nbytes + m.indptr.nbytes)


def bilinear_bytes_bound(m: sp.csr_matrix) -> int:
    """Bytes of a bilinear-interpolation CSR matrix of ``m``'s rows and dtypes with all
    four weights of every row stored (points on the pixel nodes store fewer)."""
    return int(m.shape[0] * 4 * (m.data.itemsize + m.indices.itemsize) + m.indptr.nbytes)


def check_model_memory(cfg: SystemConfig, oversampling: int, parts: dict[str, float]) -> None:
    """Refuse (MorfeoError, exit 2) a model whose remaining operators ``parts`` (name →
    bytes still to allocate) exceed the memory budget (``compute.memory_limit_gib``,
    default the machine's available memory *now*, with the products already read),
    before they are built: a clear error naming ``validation.oversampling`` rather than
    the operating system killing the process. The layer operators grow as the square of
    the oversampling (samples per subaperture)."""
    from morfeo_calib.errors import MorfeoError
    from morfeo_calib.pipeline.build import memory_limit_bytes

    limit, source = memory_limit_bytes(cfg)
    need = float(sum(parts.values()))
    if limit is None or need <= limit:
        return
    listed = ", ".join(f"{k} {v / 2**30:.3g} GiB" for k, v in parts.items())
    raise MorfeoError(
        f"the runner's model needs ≈ {need / 2**30:.3g} GiB more ({listed}) at "
        f"oversampling {oversampling}, more than the memory budget of "
        f"{limit / 2**30:.3g} GiB ({source}); use a coarser validation.oversampling"
    )


class PhysicalModel:
    """Independent closed-loop truth model of a configuration (module docstring)."""

    def __init__(
        self,
        cfg: SystemConfig,
        *,
        zenith_angle_deg: float | None = None,
        seed: int = 0,
        options: RunnerOptions | None = None,
    ) -> None:
        opt = options or RunnerOptions()
        self.cfg = cfg
        self.options = opt
        self.zenith_angle_deg = (
            cfg.atmosphere.zenith_angle_deg if zenith_angle_deg is None else zenith_angle_deg
        )
        z = self.zenith_angle_deg
        self.pixel_m = screen_pixel_m(cfg, opt.oversampling)
        self.layers = atmosphere_layers(cfg, z)
        seeds = np.random.SeedSequence(seed).spawn(len(self.layers) + 1)
        self._noise_seed = seeds[-1]
        self._noise_rng = np.random.default_rng(seeds[-1])

        # ---------------------------------------------------------------- sensors
        srcs = derived.sources(cfg, z)
        rng_lgs = derived.lgs_range_m(cfg, z)
        airmass = derived.airmass(cfg, z)
        unknown = set(opt.spot_fwhm_arcsec) - {w.name for w in cfg.wfs}
        if unknown:
            raise ValueError(f"spot FWHM for unknown WFS: {sorted(unknown)}")
        unknown = set(opt.wfs_pupil) - {w.name for w in cfg.wfs}
        if unknown:
            raise ValueError(f"true pupil image for unknown WFS: {sorted(unknown)}")
        self.wfs: list[ShackHartmannWFS] = []
        self.slope_slices: dict[str, slice] = {}
        start = 0
        for w in cfg.wfs:
            smp = subaperture_sampling(
                cfg, w, self.pixel_m, opt.slope_frame, opt.wfs_pupil.get(w.name)
            )
            fwhm = opt.spot_fwhm_arcsec.get(w.name)
            noise = wfs_noise_model(
                cfg,
                w,
                smp,
                zenith_angle_deg=z,
                spot_fwhm_rad=None if fwhm is None else fwhm * ARCSEC,
            )
            sensor = ShackHartmannWFS(
                w,
                smp,
                noise,
                lgs_range_m=rng_lgs if w.kind == "lgs" else None,
                airmass=airmass,
            )
            self.wfs.append(sensor)
            self.slope_slices[w.name] = slice(start, start + sensor.n_slopes)
            start += sensor.n_slopes
        self.n_slopes = start
        self._wfs_sources = [srcs[w.source] for w in cfg.wfs]

        # ---------------------------------------------------------------- science
        self.directions: ScienceDirections = science_directions(cfg, opt.field_step_arcsec)
        self.science_pupil = SciencePupil(cfg, opt.science_samples)

        # ---------------------------------------------------------------- DMs
        # (their placement and command slices; the dense interaction after the layers)
        self.dms: list[GaussianDM] = config_dms(cfg, opt.dm_misregistration)
        names = {d.name for d in self.dms}
        for wname, dname in opt.wfs_dm_misregistration:
            if wname not in self.slope_slices or dname not in names:
                raise ValueError(f"misregistration for unknown pair ({wname!r}, {dname!r})")
        self.command_slices: dict[str, slice] = {}
        start = 0
        for d in self.dms:
            self.command_slices[d.name] = slice(start, start + d.n_actuators)
            start += d.n_actuators
        self.n_commands = start

        # ---------------------------------------------------------------- layers
        gradient = sp.block_diag([s.sampling.gradient for s in self.wfs], format="csr")
        self.screens: list[FrozenFlowScreen] = []
        self._layer_to_slopes: list[sp.csr_matrix] = []
        self._layer_to_science: list[sp.csr_matrix] = []
        lam_ref = reference_wavelength_m(cfg)
        planes = []
        if not opt.atmosphere:
            self.layers = []
        for layer in self.layers:
            wfs_pts = [self._wfs_plane_points(i, layer.distance_m) for i in range(len(self.wfs))]
            sci_pts = self._science_plane_points(layer.distance_m)
            all_x = np.concatenate([p[0] for p in wfs_pts] + [sci_pts[0]])
            all_y = np.concatenate([p[1] for p in wfs_pts] + [sci_pts[1]])
            planes.append((wfs_pts, sci_pts, bounding_grid(all_x, all_y, self.pixel_m, margin=1)))
        check_screen_memory(cfg, self.layers, [w for _, _, w in planes])
        for k, layer in enumerate(self.layers):
            wfs_pts, sci_pts, window = planes[k]
            self.screens.append(
                FrozenFlowScreen(
                    layer,
                    window,
                    opt.duration_s,
                    np.random.default_rng(seeds[k]),
                    outer_scale_m=cfg.atmosphere.outer_scale_m,
                    wavelength_m=lam_ref,
                    subharmonic_levels=opt.subharmonic_levels,
                )
            )
            interp = sp.vstack([window.bilinear(px, py) for px, py in wfs_pts], format="csr")
            self._layer_to_slopes.append((gradient @ interp).tocsr())
            self._layer_to_science.append(window.bilinear(*sci_pts))
            del interp
            if k == 0:  # the first layer's operators size the others (same sample sets)
                per_layer = csr_bytes(self._layer_to_slopes[0]) + bilinear_bytes_bound(
                    self._layer_to_science[0]
                )
                screens, _ = screen_memory_bytes(self.layers[1:], [w for _, _, w in planes[1:]])
                check_model_memory(
                    cfg,
                    opt.oversampling,
                    {
                        f"{len(self.layers) - 1} more layer operators": per_layer
                        * (len(self.layers) - 1),
                        "their phase screens": screens,
                        "the DM interaction": 8.0 * self.n_slopes * self.n_commands,
                    },
                )

        # ---------------------------------------------------------------- DMs
        self._dm_to_slopes: np.ndarray | None = None
        if opt.atmosphere:
            self._dm_to_slopes = self._dense_dm_to_slopes()
        self._dm_samplers: list[DMGridSampler] = [
            DMGridSampler(d, *self._science_plane_points(d.distance_m), self.pixel_m)
            for d in self.dms
        ]

    def dm_block(self, wfs_name: str, dm_name: str) -> np.ndarray:
        """The slopes [rad] of ``wfs_name`` per metre of stroke of each actuator of
        ``dm_name`` (n_slopes of the WFS, n_actuators of the DM), computed afresh: the
        DM with its true placement as that WFS sees it, sampled at the WFS's points on the
        DM's plane through the SH model."""
        i = next(k for k, s in enumerate(self.wfs) if s.name == wfs_name)
        d = next(x for x in self.dms if x.name == dm_name)
        px, py = self._wfs_plane_points(i, d.distance_m)
        return _slopes_of_influence(
            self.wfs[i].sampling.gradient, self.dm_seen_by(wfs_name, dm_name), px, py
        )

    def _dense_dm_to_slopes(self) -> np.ndarray:
        out = np.zeros((self.n_slopes, self.n_commands))
        for d in self.dms:
            cols = self.command_slices[d.name]
            for s in self.wfs:
                out[self.slope_slices[s.name], cols] = self.dm_block(s.name, d.name)
        return out

    # ------------------------------------------------------------------ geometry

    def _wfs_plane_points(self, i: int, distance_m: float) -> tuple[np.ndarray, np.ndarray]:
        smp = self.wfs[i].sampling
        src = self._wfs_sources[i]
        return pupil_to_plane(smp.x, smp.y, src.theta_x, src.theta_y, src.range_m, distance_m)

    def _science_plane_points(self, distance_m: float) -> tuple[np.ndarray, np.ndarray]:
        p = self.science_pupil
        th = self.directions.theta
        x = p.x[None, :] + th[:, 0:1] * distance_m
        y = p.y[None, :] + th[:, 1:2] * distance_m
        return x.ravel(), y.ravel()

    def dm_seen_by(self, wfs_name: str, dm_name: str) -> GaussianDM:
        """The DM ``dm_name`` with its true placement as ``wfs_name`` sees it."""
        dm = next(d for d in self.dms if d.name == dm_name)
        extra = self.options.wfs_dm_misregistration.get((wfs_name, dm_name))
        if extra is None:
            return dm
        placement: AffineMap = dm.placement.then(extra.affine())
        return dm.with_placement(placement)

    def wfs_by_name(self, name: str) -> ShackHartmannWFS:
        for s in self.wfs:
            if s.name == name:
                return s
        raise KeyError(name)

    # ------------------------------------------------------------------ states

    def reset_noise(self) -> None:
        """Restart the WFS noise sequence from the model's seed (the screens are functions
        of time alone): a second run on the same model sees the same noise draws."""
        self._noise_rng = np.random.default_rng(self._noise_seed)

    def inhibit(self, wfs_name: str, inhibited: bool = True) -> None:
        """Inhibit (or restore) a WFS: an inhibited WFS reads zero slopes."""
        self.wfs_by_name(wfs_name).inhibited = inhibited

    def set_sodium_altitude_error(
        self, delta_altitude_m: float | dict[str, float], wfs_names: list[str] | None = None
    ) -> None:
        """Vertical sodium altitude error [m]: one value for the LGS WFSs (or
        ``wfs_names``), or a mapping WFS name → value (differential focus)."""
        if isinstance(delta_altitude_m, dict):
            for name, v in delta_altitude_m.items():
                self.wfs_by_name(name).set_sodium_altitude_error(v)
            return
        targets = wfs_names or [s.name for s in self.wfs if s.kind == "lgs"]
        for name in targets:
            self.wfs_by_name(name).set_sodium_altitude_error(delta_altitude_m)

    # ------------------------------------------------------------------ evaluation

    def layer_opd(self, t: float) -> list[np.ndarray]:
        """Each layer's window OPD [m] at time ``t`` [s], flattened."""
        return [s.window_opd(t).ravel() for s in self.screens]

    def _commands(self, commands: np.ndarray | None) -> np.ndarray:
        if commands is None:
            return np.zeros(self.n_commands)
        c = np.asarray(commands, dtype=float).ravel()
        if c.size != self.n_commands:
            raise ValueError(f"expected {self.n_commands} actuator commands, got {c.size}")
        return c

    @property
    def dm_to_slopes(self) -> np.ndarray:
        """The model's own DM interaction [rad per m of stroke] (slope, actuator), read-only:
        the DMs sampled on the runner's grid through its SH model, noise-free."""
        if self._dm_to_slopes is None:  # a calibration model (atmosphere=False)
            self._dm_to_slopes = self._dense_dm_to_slopes()
        v = self._dm_to_slopes.view()
        v.setflags(write=False)
        return v

    def _through_layers(
        self, operators: list, size: int, t: float, layer_opd: list[np.ndarray] | None
    ) -> np.ndarray:
        """Σ over layers of ``operator @ screen`` (the screens at ``t`` unless given)."""
        opd = self.layer_opd(t) if layer_opd is None else layer_opd
        out = np.zeros(size)
        for m, w in zip(operators, opd, strict=True):
            out += m @ w
        return out

    def geometric_slopes(
        self,
        t: float,
        commands: np.ndarray | None = None,
        layer_opd: list[np.ndarray] | None = None,
    ) -> np.ndarray:
        """Noise-free slopes [rad] of all WFSs (no inhibition, no sodium focus)."""
        s = self._through_layers(self._layer_to_slopes, self.n_slopes, t, layer_opd)
        c = self._commands(commands)
        if c.any():
            s += self.dm_to_slopes @ c
        return s

    def read(self, geometric: np.ndarray, wfs_names: list[str] | None = None) -> np.ndarray:
        """Frames of all WFSs (or of ``wfs_names``, concatenated) from geometric slopes.

        ``geometric`` is the full slope vector (e.g. averaged over a WFS's integration);
        noise is drawn at each WFS's own integration time (1/frame rate).
        """
        names = wfs_names or [s.name for s in self.wfs]
        out = []
        for name in names:
            sl = self.slope_slices[name]
            out.append(
                self.wfs_by_name(name).read(
                    geometric[sl], self._noise_rng, noise=self.options.noise
                )
            )
        return np.concatenate(out)

    def measure(self, t: float, commands: np.ndarray | None = None) -> np.ndarray:
        """Frames of all WFSs at time ``t``: geometric slopes, then :meth:`read`."""
        return self.read(self.geometric_slopes(t, commands))

    def science_opd(
        self,
        t: float,
        commands: np.ndarray | None = None,
        layer_opd: list[np.ndarray] | None = None,
    ) -> np.ndarray:
        """Residual OPD [m] (n_directions, n_points) on the science pupil samples."""
        n = len(self.directions) * self.science_pupil.n_points
        r = self._through_layers(self._layer_to_science, n, t, layer_opd)
        c = self._commands(commands)
        if c.any():
            self._add_dm_science(r, c)
        return r.reshape(len(self.directions), -1)

    def _add_dm_science(self, out: np.ndarray, c: np.ndarray) -> None:
        """``out`` (flattened science samples) += the DMs' OPD of strokes ``c``."""
        for d, smp in zip(self.dms, self._dm_samplers, strict=True):
            out += smp.sample(c[self.command_slices[d.name]])

    def dm_science_opd(self, commands: np.ndarray) -> np.ndarray:
        """The DMs' OPD [m] (n_directions, n_points) on the science pupil samples for
        actuator strokes ``commands`` [m, all DMs]: :meth:`science_opd` without the
        atmosphere (linear in the commands)."""
        out = np.zeros(len(self.directions) * self.science_pupil.n_points)
        self._add_dm_science(out, self._commands(commands))
        return out.reshape(len(self.directions), -1)

    def source_opd(
        self,
        x: np.ndarray,
        y: np.ndarray,
        theta_x: float,
        theta_y: float,
        range_m: float,
        t: float,
        commands: np.ndarray | None = None,
        *,
        seen_by: str | None = None,
    ) -> np.ndarray:
        """OPD [m] a source (θ [rad], range [m]; ``inf`` at infinity) sees at pupil points.

        Built on the fly (a diagnostic, not the per-step path): every layer by bilinear
        interpolation of its window, every DM exactly, at its true placement — as the WFS
        ``seen_by`` sees it when given (its extra misregistrations included).
        """
        x = np.asarray(x, dtype=float).ravel()
        y = np.asarray(y, dtype=float).ravel()
        out = np.zeros(x.size)
        for screen, w in zip(self.screens, self.layer_opd(t), strict=True):
            px, py = pupil_to_plane(x, y, theta_x, theta_y, range_m, screen.layer.distance_m)
            out += screen.grid.bilinear(px, py) @ w
        c = self._commands(commands)
        for d in self.dms:
            dm = self.dm_seen_by(seen_by, d.name) if seen_by else d
            px, py = pupil_to_plane(x, y, theta_x, theta_y, range_m, d.distance_m)
            out += dm.surface(px, py, c[self.command_slices[d.name]])
        return out

    def wfs_opd(self, wfs_name: str, t: float, commands: np.ndarray | None = None) -> np.ndarray:
        """OPD [m] at the sample points of WFS ``wfs_name`` (:meth:`source_opd`)."""
        i = next(k for k, s in enumerate(self.wfs) if s.name == wfs_name)
        src = self._wfs_sources[i]
        smp = self.wfs[i].sampling
        return self.source_opd(
            smp.x, smp.y, src.theta_x, src.theta_y, src.range_m, t, commands, seen_by=wfs_name
        )

    def science(
        self,
        t: float,
        commands: np.ndarray | None = None,
        layer_opd: list[np.ndarray] | None = None,
    ) -> ScienceResult:
        """Residual WFE, Strehl and tip-tilt in every science direction at time ``t``."""
        return self.science_pupil.evaluate(
            self.science_opd(t, commands, layer_opd), self.options.science_wavelength_m
        )

    def step(
        self, t: float, commands: np.ndarray | None = None, *, with_science: bool = True
    ) -> StepOutput:
        """One step: screens at ``t``, all WFS frames and (optionally) science metrics."""
        opd = self.layer_opd(t)
        slopes = self.read(self.geometric_slopes(t, commands, opd))
        sci = self.science(t, commands, opd) if with_science else None
        return StepOutput(slopes=slopes, science=sci)


#: Largest dense influence block evaluated at once while building the DM → slopes matrix.
INFLUENCE_BLOCK_BYTES = 256 * 2**20


def _slopes_of_influence(gradient, dm: GaussianDM, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """``gradient @ influence(px, py)`` (n_slopes, n_actuators) without holding the whole
    dense influence matrix: sample blocks of at most :data:`INFLUENCE_BLOCK_BYTES`
    (a full-scale LGS WFS has ~6e5 samples × 4600 M4 actuators, 21 GiB at once)."""
    g = sp.csc_matrix(gradient)
    n_samples = px.size
    step = max(1, int(INFLUENCE_BLOCK_BYTES // (8 * max(dm.n_actuators, 1))))
    if step >= n_samples:
        return g @ dm.influence(px, py)
    out = np.zeros((g.shape[0], dm.n_actuators))
    for a in range(0, n_samples, step):
        b = min(a + step, n_samples)
        out += g[:, a:b] @ dm.influence(px[a:b], py[a:b])
    return out
