"""The runner's Shack-Hartmann model: geometric slopes from phase, and the sensor states.

Independent of ``interaction/``: this is the simulated truth.

**Sampling.** Each WFS samples the pupil on its own lenslet-aligned grid: every valid
subaperture (``config.derived.valid_subaperture_map``: the RTC's configured set) carries
m × m points at spacing ``d/m`` in the lenslet frame (d the lenslet pitch, m chosen so
that d/m is close to the runner's pupil pixel, :func:`subaperture_sampling`), mapped to
the pupil frame by the lenslet rotation and the *true* pupil image on the lenslets
(:class:`TruePupilImage`). A point is illuminated when the pupil transmits there (point
sampling of the annulus and spiders).

**True pupil image** (:class:`TruePupilImage`, the runner's own code, independent of
``sensors/lenslets``): the pupil point p [m] is imaged at lenslet-frame point
``w = S·R(−ρ)·p + d·(s_x, s_y)`` (ρ the lenslet rotation, ``S = [[1+m+a0, a45], [a45,
1+m−a0]]``, shift in subapertures along the lenslet axes; the convention of
``wfs[i].pupil_registration``), so a lenslet-frame sample w looks at
``p = R(ρ)·S⁻¹·(w − d·s)``. By default it is the configured registration; the gate's
truth (``validation.true_wfs_pupil``) overrides it. Slopes stay gradients along the
lenslet axes (what the detector measures; a magnified pupil image reads tilts divided
by ``1 + m``). A configured valid subaperture that the true pupil leaves without an
illuminated sample pair reads zero (no spot) when the true image is displaced.

**Slopes.** The geometric slope is the mean OPD gradient over the illuminated part of
the subaperture — what a centroiding SH measures for a diffraction-free spot, and the
DESIGN.md convention. It is computed as the mean of the finite differences between
neighbouring sample pairs whose two points are both illuminated, along the lenslet u
(then v) axis, divided by the spacing. For a tilt this is exact; for a quadratic OPD
each difference is the exact gradient at the pair's midpoint, so focus gives slopes
linear in the (illuminated-area) centre of the subaperture. Slopes are in radians,
per WFS all x then all y over the valid subapertures in row-major lenslet order.
``frame="lenslet"`` (default) reports x/y along the lenslet axes (what a detector aligned
with a rotated lenslet array measures); ``frame="pupil"`` rotates them to the pupil axes.

**Noise**: :mod:`morfeo_calib.runner.sh_noise` (photon and read noise of a CoG
centroider, LGS elongation); a :class:`ShackHartmannWFS` adds one realisation per frame.

**Sodium focus.** An LGS at range H sends a spherical wave: the OPD on the pupil is
``√(H² + r²) − H ≈ r²/(2H)`` (path excess at radius r, delay convention of the layer
OPD). The WFS is referenced to the nominal range H; at H + δH it sees
``ΔOPD(r) = r²/(2(H + δH)) − r²/(2H) ≈ −δH · r²/(2H²)``, a pure focus: slopes
``−(δH/H²)·(x_c, y_c)`` at the subaperture centre (x_c, y_c) (illuminated-area centre;
in the slope frame), i.e. Zernike focus ``a₄ = −δH R²/(4√3 H²)`` [m rms] over a pupil
of radius R. A vertical sodium altitude error δh gives δH = δh · airmass. With the
ELT (R = 19.25 m) at 30°, δh = 10 m gives |a₄| ≈ 57 nm rms.

**Inhibition.** An inhibited WFS (laser propagation stopped) reads zero slopes, as the
RTC injects (seed, "LGS WFS Slope Calculation").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from morfeo_calib.config import derived
from morfeo_calib.config.models import SystemConfig, WavefrontSensor
from morfeo_calib.runner.sh_noise import NoiseModel
from morfeo_calib.units import DEG

SLOPE_FRAMES = ("lenslet", "pupil")

# ------------------------------------------------------------------ sampling


@dataclass(frozen=True, eq=False)
class SubapertureSampling:
    """Lenslet-aligned sample points of one WFS and its slope operator (module docstring).

    ``x``, ``y`` (n_points,) are the illuminated sample points in the pupil frame [m];
    ``gradient`` (2·n_valid, n_points) maps OPD at those points [m] to slopes [rad].
    Centres (n_valid,) are the illuminated-area centres of the valid subapertures, in
    the pupil frame (``centre_x``, ``centre_y``) and in the slope frame
    (``centre_sx``, ``centre_sy``).
    """

    name: str
    n_subap: int
    pitch_m: float
    rotation_rad: float
    samples_per_subap: int
    frame: str
    valid: np.ndarray
    x: np.ndarray
    y: np.ndarray
    subaperture: np.ndarray
    illuminated_fraction: np.ndarray
    centre_x: np.ndarray
    centre_y: np.ndarray
    centre_sx: np.ndarray
    centre_sy: np.ndarray
    gradient: sp.csr_matrix

    @property
    def n_valid(self) -> int:
        return int(self.valid.sum())

    @property
    def n_slopes(self) -> int:
        return 2 * self.n_valid

    @property
    def spacing_m(self) -> float:
        return self.pitch_m / self.samples_per_subap

    def slopes(self, opd: np.ndarray) -> np.ndarray:
        """Geometric slopes [rad] of OPD [m] given at the sample points."""
        return self.gradient @ np.asarray(opd, dtype=float)

    def to_slope_frame(self, vx: np.ndarray, vy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pupil-frame vector components expressed in the slope frame."""
        if self.frame == "pupil":
            return np.asarray(vx, dtype=float), np.asarray(vy, dtype=float)
        c, s = math.cos(self.rotation_rad), math.sin(self.rotation_rad)
        return c * vx + s * vy, -s * vx + c * vy


@dataclass(frozen=True)
class TruePupilImage:
    """The runner's true pupil image on a lenslet array (module docstring): shift in
    subapertures along the lenslet axes, magnification and anamorphosis (dimensionless)."""

    shift_x_subap: float = 0.0
    shift_y_subap: float = 0.0
    magnification: float = 0.0
    anamorphosis_0: float = 0.0
    anamorphosis_45: float = 0.0

    @classmethod
    def from_config(cls, reg) -> TruePupilImage:
        """From a ``PupilRegistration`` of the configuration."""
        return cls(
            float(reg.shift_x_subap),
            float(reg.shift_y_subap),
            float(reg.magnification),
            float(reg.anamorphosis_0),
            float(reg.anamorphosis_45),
        )

    @property
    def is_nominal(self) -> bool:
        return self == TruePupilImage()

    def lenslet_to_pupil(
        self, u: np.ndarray, v: np.ndarray, rotation_rad: float, pitch_m: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Pupil points [m] seen by lenslet-frame points (u, v) [m]: ``R(ρ)·S⁻¹·(w − d·s)``."""
        g = 1.0 + self.magnification
        sxx, syy, sxy = g + self.anamorphosis_0, g - self.anamorphosis_0, self.anamorphosis_45
        det = sxx * syy - sxy * sxy
        a = np.asarray(u, dtype=float) - pitch_m * self.shift_x_subap
        b = np.asarray(v, dtype=float) - pitch_m * self.shift_y_subap
        p = (syy * a - sxy * b) / det  # S⁻¹ (symmetric 2×2)
        q = (-sxy * a + sxx * b) / det
        c, s = math.cos(rotation_rad), math.sin(rotation_rad)
        return c * p - s * q, s * p + c * q


def true_pupil_image(cfg: SystemConfig, wfs: WavefrontSensor, override=None) -> TruePupilImage:
    """The runner's true pupil image of ``wfs``: ``override`` (a TruePupilImage or a
    ``PupilRegistration``), else ``validation.true_wfs_pupil[wfs]``, else the configured
    ``wfs.pupil_registration``."""
    if isinstance(override, TruePupilImage):
        return override
    if override is not None:
        return TruePupilImage.from_config(override)
    reg = cfg.validation.true_wfs_pupil.get(wfs.name, wfs.pupil_registration)
    return TruePupilImage.from_config(reg)


def _lenslet_centres(n: int, pitch_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Lenslet-frame centres (n, n) [m]: column j along u (axis 1), row i along v."""
    c = (np.arange(n) - 0.5 * (n - 1)) * pitch_m
    return np.meshgrid(c, c)


def samples_per_subaperture(pitch_m: float, spacing_m: float) -> int:
    """Sub-grid size m across a lenslet of ``pitch_m`` for a target spacing (≥ 2)."""
    return max(2, round(pitch_m / spacing_m))


def subaperture_sampling(
    cfg: SystemConfig,
    wfs: WavefrontSensor,
    spacing_m: float,
    frame: str = "lenslet",
    pupil_image: TruePupilImage | None = None,
) -> SubapertureSampling:
    """Sample points and slope operator of ``wfs`` at about ``spacing_m`` (module
    docstring); ``pupil_image``: the true pupil image (default :func:`true_pupil_image`)."""
    if frame not in SLOPE_FRAMES:
        raise ValueError(f"frame must be one of {SLOPE_FRAMES}")
    image = true_pupil_image(cfg, wfs, pupil_image)
    pitch = cfg.telescope.diameter_m / wfs.n_subap
    rotation = wfs.lenslet_rotation_deg * DEG
    valid = np.array(derived.valid_subaperture_map(cfg, wfs), dtype=bool)
    pup = derived.pupil(cfg)
    m = samples_per_subaperture(pitch, spacing_m)
    h = pitch / m
    uu, vv = _lenslet_centres(wfs.n_subap, pitch)
    uc, vc = uu[valid], vv[valid]  # row-major order of the valid subapertures
    nv = uc.size
    off = (np.arange(m) - 0.5 * (m - 1)) * h
    u = uc[:, None, None] + off[None, None, :]  # (nv, m[v], m[u])
    v = vc[:, None, None] + off[None, :, None]
    u, v = np.broadcast_arrays(u, v)
    x, y = _to_pupil(image, u, v, rotation, pitch)
    lit = pup.transmission(x, y)
    idx = np.full(lit.shape, -1, dtype=np.int64)
    idx[lit] = np.arange(int(lit.sum()))
    sub = np.broadcast_to(np.arange(nv)[:, None, None], lit.shape)[lit]

    rows, cols, vals = [], [], []
    for axis, row0 in ((2, 0), (1, nv)):  # u: along the last axis; v: along axis 1
        a = [slice(None)] * 3
        b = [slice(None)] * 3
        a[axis], b[axis] = slice(None, -1), slice(1, None)
        pair = lit[tuple(a)] & lit[tuple(b)]
        n_pairs = pair.sum(axis=(1, 2))
        if np.any(n_pairs == 0) and image.is_nominal:
            bad = int(np.flatnonzero(n_pairs == 0)[0])
            raise ValueError(
                f"{wfs.name}: valid subaperture {bad} has no illuminated sample pair "
                f"along {'u' if axis == 2 else 'v'}; sample the pupil more finely"
            )
        k = np.broadcast_to(np.arange(nv)[:, None, None], pair.shape)[pair]
        w = 1.0 / (h * n_pairs[k])  # a dark subaperture has no pair: its row stays zero
        i_lo, i_hi = idx[tuple(a)][pair], idx[tuple(b)][pair]
        rows += [row0 + k, row0 + k]
        cols += [i_hi, i_lo]
        vals += [w, -w]
    g = sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
        shape=(2 * nv, int(lit.sum())),
    )
    g.sum_duplicates()
    if frame == "pupil":
        c, s = math.cos(rotation), math.sin(rotation)
        eye = sp.identity(nv, format="csr")
        g = sp.bmat([[c * eye, -s * eye], [s * eye, c * eye]], format="csr") @ g

    count = lit.sum(axis=(1, 2))
    safe = np.maximum(count, 1)
    cu = np.where(count > 0, np.where(lit, u, 0.0).sum(axis=(1, 2)) / safe, uc)
    cv = np.where(count > 0, np.where(lit, v, 0.0).sum(axis=(1, 2)) / safe, vc)
    cx, cy = _to_pupil(image, cu, cv, rotation, pitch)
    csx, csy = (cu, cv) if frame == "lenslet" else (cx, cy)
    return SubapertureSampling(
        name=wfs.name,
        n_subap=wfs.n_subap,
        pitch_m=pitch,
        rotation_rad=rotation,
        samples_per_subap=m,
        frame=frame,
        valid=valid,
        x=x[lit],
        y=y[lit],
        subaperture=sub,
        illuminated_fraction=count / (m * m),
        centre_x=cx,
        centre_y=cy,
        centre_sx=csx,
        centre_sy=csy,
        gradient=g.tocsr(),
    )


def _to_pupil(image: TruePupilImage, u, v, rotation: float, pitch: float):
    """Lenslet-frame points → pupil points; the nominal image is the bare rotation."""
    if image.is_nominal:
        c, s = np.cos(rotation), np.sin(rotation)
        return c * u - s * v, s * u + c * v
    return image.lenslet_to_pupil(u, v, rotation, pitch)


# ------------------------------------------------------------------ the sensor


class ShackHartmannWFS:
    """One runner WFS: sampling, noise, and the inhibition and sodium-focus states.

    :meth:`read` turns geometric slopes (from the runner's propagation) into a frame:
    zero when inhibited, else geometric + sodium focus (LGS) + a noise realisation.
    """

    def __init__(
        self,
        cfg: WavefrontSensor,
        sampling: SubapertureSampling,
        noise: NoiseModel,
        *,
        lgs_range_m: float | None = None,
        airmass: float = 1.0,
    ) -> None:
        self.config = cfg
        self.name = cfg.name
        self.kind = cfg.kind
        self.sampling = sampling
        self.noise = noise
        self.lgs_range_m = lgs_range_m
        self.airmass = airmass
        self.inhibited = False
        self.sodium_range_error_m = 0.0
        # Slopes of the OPD r²/2 (r from the pupil centre): the unit focus pattern.
        self._half_r2_slopes = sampling.slopes(0.5 * (sampling.x**2 + sampling.y**2))

    @property
    def n_slopes(self) -> int:
        return self.sampling.n_slopes

    def set_sodium_altitude_error(self, delta_altitude_m: float) -> None:
        """Vertical sodium altitude error δh [m] (LGS only): range error δh·airmass."""
        if self.kind != "lgs":
            raise ValueError(f"{self.name} is not an LGS WFS")
        self.sodium_range_error_m = float(delta_altitude_m) * self.airmass

    def sodium_focus_slopes(self, delta_range_m: float | None = None) -> np.ndarray:
        """Slopes [rad] of the focus ``−δH r²/(2H²)`` for a range error δH [m]."""
        if self.lgs_range_m is None:
            return np.zeros(self.n_slopes)
        dh = self.sodium_range_error_m if delta_range_m is None else delta_range_m
        return -(dh / self.lgs_range_m**2) * self._half_r2_slopes

    def read(
        self, geometric: np.ndarray, rng: np.random.Generator | None, *, noise: bool = True
    ) -> np.ndarray:
        """One frame [rad] from geometric slopes: inhibition, sodium focus, noise."""
        if self.inhibited:
            return np.zeros(self.n_slopes)
        out = np.array(geometric, dtype=float, copy=True)
        if self.sodium_range_error_m:
            out += self.sodium_focus_slopes()
        if noise:
            if rng is None:
                raise ValueError("noise needs a random generator")
            out += self.noise.sample(rng)
        return out
