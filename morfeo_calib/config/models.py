"""The system configuration: frozen pydantic v2 models with units in the field names.

Every model forbids unknown keys and is immutable once built. Quantities a user types
are physical inputs; everything that follows from them (airmass, LGS range, footprints,
valid subapertures, actuator counts, normalised projection weights) is computed in
:mod:`morfeo_calib.config.derived` and never typed by hand.

Conventions used by the fields:

* Distances of reconstruction layers and DMs are *along the line of sight* (seed Sec.
  "Reconstruction Reference System"); turbulence and sodium altitudes are *vertical*
  above the site.
* Sky positions are polar: ``radius_arcsec`` and ``position_angle_deg`` with
  (θx, θy) = r·(cos PA, sin PA), x along array axis 1, y along axis 0.
* Mode indices are Noll-like and 1-based in a basis ordered by spatial frequency:
  1 piston, 2–3 tip/tilt, 4 focus, 5–6 astigmatism, 7–10 third radial order.
  ``first_mode`` is the index of the first controlled mode, ``n_modes`` how many follow.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_serializer, model_validator

from morfeo_calib.config.paths import ConfigFile

#: Fields left out of configuration dumps at their default (``name: default as JSON``),
#: so that configurations that do not use them keep their product keys and hashes; a
#: stage that declares one of them reads the default (:mod:`morfeo_calib.pipeline.keys`).
OMITTED_AT_DEFAULT: dict[str, object] = {
    "pupil_registration": {
        "shift_x_subap": 0.0,
        "shift_y_subap": 0.0,
        "magnification": 0.0,
        "anamorphosis_0": 0.0,
        "anamorphosis_45": 0.0,
    },
    "true_wfs_pupil": {},
    "actuator_selection": "centre",
    "actuator_min_influence": 0.01,
    "actuator_positions_m": None,
    "ref_step_check": True,
    "ngs_centroiding": {
        "window_pixels": {},
        "sky_mag_arcsec2": {"V": 21.71, "R": 20.93, "I": 19.65, "J": 16.5, "H": 14.4, "K": 13.0},
    },
}

PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Finite = Annotated[float, Field(allow_inf_nan=False)]
Fraction = Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)]
Band = Literal["V", "R", "I", "J", "H", "K", "Na"]


class Frozen(BaseModel):
    """Base of every configuration model: immutable, unknown keys refused."""

    model_config = ConfigDict(frozen=True, extra="forbid", validate_default=True)


# --------------------------------------------------------------------------- telescope


class Telescope(Frozen):
    """Telescope pupil and fields (ELT defaults: seed and REFERENCES.md)."""

    diameter_m: PositiveFloat = 38.5
    obstruction_ratio: Annotated[float, Field(ge=0, lt=1)] = 0.283
    n_spiders: Annotated[int, Field(ge=0, le=12)] = 6
    spider_width_m: NonNegFloat = 0.5
    spider_angle_deg: Finite = 0.0
    pupil_samples: Annotated[int, Field(ge=16, le=8192)] = 480
    technical_fov_arcsec: PositiveFloat = 160.0
    science_fov_arcsec: PositiveFloat = 60.0


class Site(Frozen):
    """Observatory site (geodetic; ELT at Cerro Armazones by default, REFERENCES.md).

    Longitude is positive east. Used by :mod:`morfeo_calib.schedule` for the elevation,
    parallactic angle and darkness over a night.
    """

    latitude_deg: Annotated[float, Field(ge=-90, le=90)] = -24.589
    longitude_deg: Annotated[float, Field(ge=-180, le=360)] = -70.192
    altitude_m: Annotated[float, Field(ge=-500, le=9000)] = 3046.0


# -------------------------------------------------------------------------- atmosphere


class Atmosphere(Frozen):
    """Turbulence profile and observing conditions.

    Give exactly one of ``seeing_arcsec`` (FWHM at ``reference_wavelength_nm``, at
    zenith) or ``r0_m`` (Fried parameter at the reference wavelength, at zenith); they
    relate by seeing = 0.98 λ / r0. Layer heights are vertical above the site; the four
    per-layer sequences have one entry per layer.
    """

    seeing_arcsec: PositiveFloat | None = None
    r0_m: PositiveFloat | None = None
    reference_wavelength_nm: PositiveFloat = 500.0
    outer_scale_m: PositiveFloat = 25.0
    zenith_angle_deg: Annotated[float, Field(ge=0, lt=80)] = 30.0
    heights_m: tuple[NonNegFloat, ...]
    cn2_fractions: tuple[NonNegFloat, ...]
    wind_speed_m_s: tuple[NonNegFloat, ...]
    wind_direction_deg: tuple[Finite, ...]


# ---------------------------------------------------------------- reconstruction layers


class ReconstructionLayer(Frozen):
    """A reconstruction layer at a fixed distance along the line of sight.

    Its modes are built on a zonal grid of pitch ``pitch_m`` over the layer's meta-pupil;
    the grid must carry ``first_mode + n_modes − 1`` modes.
    """

    distance_m: NonNegFloat
    n_modes: Annotated[int, Field(ge=1)]
    first_mode: Annotated[int, Field(ge=1)] = 5
    pitch_m: PositiveFloat


# ------------------------------------------------------------------------ guide stars


class LGSAsterism(Frozen):
    """Sodium laser guide stars on a circle; LGS ``k`` is named ``LGS{k+1}``.

    ``launch_position_angles_deg`` defaults to the beacons' own position angles (side
    launch behind each beacon); launch positions lie on the circle ``launch_radius_m``
    in the pupil plane.
    """

    radius_arcsec: PositiveFloat = 45.0
    position_angles_deg: tuple[Finite, ...] = (30.0, 90.0, 150.0, 210.0, 270.0, 330.0)
    sodium_altitude_m: PositiveFloat = 90000.0
    sodium_thickness_m: PositiveFloat = 10000.0
    wavelength_nm: PositiveFloat = 589.0
    launch_radius_m: NonNegFloat = 22.0
    launch_position_angles_deg: tuple[Finite, ...] | None = None
    photons_per_m2_per_s: PositiveFloat = 5.0e6


class NaturalGuideStar(Frozen):
    """A natural guide star: polar position and magnitudes per photometric band."""

    name: Annotated[str, Field(min_length=1)]
    radius_arcsec: NonNegFloat
    position_angle_deg: Finite = 0.0
    magnitudes: dict[Band, Finite]


# ---------------------------------------------------------------------------- sensors


class NGSCentroiding(Frozen):
    """The NGS WFSs' slope computer: a centre of gravity in a fixed window around the spot
    (seed Sec. "NGS WFS Slope Calculation"; noise model in
    :mod:`morfeo_calib.sensors.windowed_cog`).

    ``window_pixels``: NGS WFS name → side of the square CoG window [pixels, ≥ 2: a
    one-pixel CoG does not respond to the spot]; a WFS not
    listed uses ``clip(ceil(2·FWHM/p), 2, min(pixels_per_subap, fov/p))`` with the noise
    model's spot FWHM (LO: about 3 pixels). ``sky_mag_arcsec2``: sky surface brightness
    per band [mag arcsec⁻²] whose photon noise enters each window pixel; defaults: Cerro
    Paranal, dark time, zenith (V, R, I: Patat 2003, A&A 400, 1183; J, H, K: Cuby et al.
    2000, The Messenger 101, 2), assumed for Armazones.
    """

    window_pixels: dict[str, Annotated[int, Field(ge=2)]] = {}
    sky_mag_arcsec2: dict[Band, Finite] = {
        "V": 21.71,
        "R": 20.93,
        "I": 19.65,
        "J": 16.5,
        "H": 14.4,
        "K": 13.0,
    }


class PupilRegistration(Frozen):
    """Registration of the pupil image on a WFS's lenslet array (seed Sec. "WFS Pupil
    Image Control"; :mod:`morfeo_calib.sensors.lenslets`).

    The pupil point ``p`` [m] is imaged on the lenslets at
    ``S · R(−lenslet_rotation) · p + d · (shift_x_subap, shift_y_subap)`` (lenslet frame
    at pupil scale, ``d`` the lenslet pitch): the lenslet rotation first, then the
    stretch ``S = [[1+m+a0, a45], [a45, 1+m−a0]]`` (``m`` = ``magnification``, ``a0``/``a45``
    the anamorphosis terms, along the lenslet axes), then the shift in **fractions of a
    subaperture** along the lenslet axes u (x) and v (y); positive: the pupil image
    moves towards +u/+v. Identity (all zero) by default; ``pupil estimate`` fits it from
    subaperture flux maps and a valid ``pupil_registration`` product supersedes it.
    """

    shift_x_subap: Annotated[float, Field(ge=-5, le=5, allow_inf_nan=False)] = 0.0
    shift_y_subap: Annotated[float, Field(ge=-5, le=5, allow_inf_nan=False)] = 0.0
    magnification: Annotated[float, Field(gt=-0.5, lt=0.5)] = 0.0
    anamorphosis_0: Annotated[float, Field(gt=-0.5, lt=0.5)] = 0.0
    anamorphosis_45: Annotated[float, Field(gt=-0.5, lt=0.5)] = 0.0


class WavefrontSensor(Frozen):
    """A Shack-Hartmann (or full-aperture, ``n_subap`` = 1) wavefront sensor.

    ``source`` names the guide star: ``LGS1``… for the asterism's beacons (kind
    ``lgs``), or an NGS name (kinds ``lo`` and ``ref``). The field stop ``fov_arcsec``
    cannot exceed the pixel window ``pixels_per_subap × pixel_scale_arcsec``.
    ``pupil_registration``: the pupil image on the lenslets (:class:`PupilRegistration`);
    the valid subapertures and the interaction model follow it.
    """

    name: Annotated[str, Field(min_length=1)]
    kind: Literal["lgs", "lo", "ref"]
    source: Annotated[str, Field(min_length=1)]
    n_subap: Annotated[int, Field(ge=1, le=256)]
    fov_arcsec: PositiveFloat
    pixels_per_subap: Annotated[int, Field(ge=1)]
    pixel_scale_arcsec: PositiveFloat
    wavelength_nm: PositiveFloat
    band: Band
    frame_rate_hz: PositiveFloat
    lenslet_rotation_deg: Finite = 0.0
    illumination_threshold: Annotated[float, Field(gt=0, le=1)] = 0.5
    read_noise_e: NonNegFloat = 0.5
    throughput: Annotated[float, Field(gt=0, le=1)] = 0.3
    pupil_registration: PupilRegistration = PupilRegistration()

    @model_serializer(mode="wrap")
    def _omit_nominal_registration(self, handler):
        # The nominal registration is left out of dumps, so that configurations that do
        # not use it keep their product keys and geometry fingerprints.
        out = handler(self)
        if isinstance(out, dict) and self.pupil_registration == PupilRegistration():
            out.pop("pupil_registration", None)
        return out


# ------------------------------------------------------------------------------- DMs


class InfluenceFunction(Frozen):
    """Actuator influence function.

    ``gaussian``: exp(−ln(1/c)·r²/p²), whose value at the neighbouring actuator (distance
    one pitch ``p``) is the mechanical coupling ``c``. ``file``: an HDF5 file holding
    the influence functions on the DM grid (see docs).
    """

    kind: Literal["gaussian", "file"] = "gaussian"
    coupling: Annotated[float, Field(gt=0, lt=1)] = 0.3
    path: ConfigFile | None = None  # relative: to the configuration file's folder

    @model_validator(mode="after")
    def _file_needs_path(self) -> InfluenceFunction:
        if self.kind == "file" and not self.path:
            raise ValueError("kind 'file' needs 'path'")
        return self


class DMMisregistration(Frozen):
    """Known mis-registration of a physical DM with respect to its ideal (virtual) grid.

    The DM appears to every WFS displaced by ``F(a) = R(rotation)·S·a + shift`` with
    ``S = [[1+m+a0, a45], [a45, 1+m−a0]]`` (``m`` = ``magnification``, ``a0``/``a45`` the
    anamorphosis terms), in the DM plane; shift in metres, rotation in degrees. Zero by
    default; a SPRINT estimate (``misregistration`` product) supersedes it.
    """

    shift_x_m: Finite = 0.0
    shift_y_m: Finite = 0.0
    rotation_deg: Annotated[float, Field(ge=-180, le=180)] = 0.0
    magnification: Annotated[float, Field(gt=-0.5, lt=0.5)] = 0.0
    anamorphosis_0: Annotated[float, Field(gt=-0.5, lt=0.5)] = 0.0
    anamorphosis_45: Annotated[float, Field(gt=-0.5, lt=0.5)] = 0.0


class DeformableMirror(Frozen):
    """A DM conjugated at ``conjugation_m`` along the line of sight.

    Actuators lie on a square grid of pitch ``pitch_m`` (projected on the conjugate
    plane) over the meta-pupil of the technical field; the usable actuator count is
    derived. ``actuator_selection`` says which grid actuators are kept
    (:func:`morfeo_calib.config.derived.dm_actuator_positions`): ``centre`` (default) —
    actuators whose centre lies within half a pitch of the annulus the technical field
    lights on the plane; ``influence`` — every actuator whose influence function reaches
    ``actuator_min_influence`` of its peak somewhere in that annulus (e.g. behind the
    central obstruction; Gaussian influence functions). ``actuator_positions_m`` gives an
    explicit list of actuator centres (x, y) [m] in the DM plane instead, on the lattice
    ``k · pitch_m`` (the runner's separable DM model needs it), no duplicates.
    """

    name: Annotated[str, Field(min_length=1)]
    conjugation_m: NonNegFloat
    pitch_m: PositiveFloat
    influence: InfluenceFunction = InfluenceFunction()
    n_modes: Annotated[int, Field(ge=1)]
    first_mode: Annotated[int, Field(ge=1)] = 2
    modal_basis: Literal["kl", "zonal", "zernike"] = "kl"
    misregistration: DMMisregistration = DMMisregistration()
    actuator_selection: Literal["centre", "influence"] = "centre"
    actuator_min_influence: Annotated[float, Field(gt=0, lt=1)] = 0.01
    actuator_positions_m: tuple[tuple[Finite, Finite], ...] | None = Field(
        default=None, min_length=1
    )

    @model_serializer(mode="wrap")
    def _omit_default_actuator_set(self, handler):
        # Left out of dumps when default: configurations without them keep their keys.
        out = handler(self)
        if isinstance(out, dict):
            defaults = {"actuator_selection": "centre", "actuator_min_influence": 0.01}
            for k, v in defaults.items():
                if out.get(k) == v:
                    out.pop(k, None)
            if out.get("actuator_positions_m", 0) is None:
                out.pop("actuator_positions_m", None)
        return out


# ------------------------------------------------------------------------ projection


class DirectionRing(Frozen):
    """``n_directions`` directions uniformly on a circle of ``radius_arcsec``."""

    radius_arcsec: NonNegFloat
    n_directions: Annotated[int, Field(ge=1)]
    weight_per_direction: PositiveFloat
    start_angle_deg: Finite = 0.0


class Projection(Frozen):
    """Directions and regularisation of the projection operator (seed Table 4).

    ``field`` picks one of the seed's two configurations, or ``custom`` with ``rings``.
    Weights must sum to 1 within 1e-3 (the seed's printed weights sum to 1.0002); they
    are renormalised exactly where used. ``tikhonov_relative`` scales the Tikhonov term
    relative to the largest eigenvalue of the normal matrix.
    """

    field: Literal["large_science_fov", "small_science_fov", "custom"] = "large_science_fov"
    rings: tuple[DirectionRing, ...] | None = None
    tikhonov_relative: NonNegFloat = 1e-3


# ------------------------------------------------------------------------------ loops


class Integrator(Frozen):
    """Leaky integrator c[k] = leak·c[k−1] + gain·e[k]."""

    kind: Literal["integrator"] = "integrator"
    gain: Annotated[float, Field(gt=0, le=2)]
    leak: Annotated[float, Field(gt=0, le=1)] = 1.0


class IIRFilter(Frozen):
    """H(z) = gain · Π(z − zᵢ) / Π(z − pᵢ) (seed Appendix A)."""

    kind: Literal["iir"] = "iir"
    gain: Annotated[float, Field(gt=0, le=2)]
    zeros: tuple[Finite, ...] = (0.85, 0.45)
    poles: tuple[Finite, ...] = (1.0, 0.995)


Controller = Annotated[Integrator | IIRFilter, Field(discriminator="kind")]


class Loop(Frozen):
    """A control loop: rate, total latency in frames of that rate, and controllers.

    ``closure_ramp_frames``: when the loop closes, the gain ramps linearly from 0 to its
    value over this many frames (seed Sec. "Gain Scheduling"); 0 closes abruptly.
    """

    rate_hz: PositiveFloat
    delay_frames: Annotated[float, Field(ge=0, le=10)]
    controller: Controller
    closure_ramp_frames: Annotated[int, Field(ge=0, le=100000)] = 100


class HOLoop(Loop):
    law: Literal["integrator", "polc"] = "polc"


class LOLoop(Loop):
    """LO loop: ``controller`` drives tip-tilt; ``focus_controller`` the other LO modes.

    ``tracking_gain``: g_track of the multirate complementary filter's offset integrator
    (seed App. B), per LO cycle (time constant 1/(g·f): 0.1 s at 500 Hz); it closes an
    extra integrator around the tip-tilt filter whenever the LO WFSs run at different
    rates, and enters the tip-tilt loop analysis then.
    """

    focus_controller: Controller
    tracking_gain: Annotated[float, Field(gt=0, lt=1)] = 0.02


class Loops(Frozen):
    """The HO, LO and Ref loops.

    The HO and LO loops (tip-tilt and focus controllers) must meet the ESO robustness
    requirement ‖S‖∞ < 2 on the rejection function with their delay; set
    ``allow_sensitivity_violation`` to accept a configuration that does not.
    """

    ho: HOLoop = HOLoop(
        rate_hz=500.0, delay_frames=3.0, controller=Integrator(gain=0.25), law="polc"
    )
    lo: LOLoop = LOLoop(
        rate_hz=500.0,
        delay_frames=2.0,
        controller=IIRFilter(gain=0.4),
        focus_controller=Integrator(gain=0.3),
    )
    ref: Loop = Loop(rate_hz=100.0, delay_frames=2.0, controller=Integrator(gain=6e-4))
    allow_sensitivity_violation: bool = False


# ---------------------------------------------------------------------------- compute


class Slurm(Frozen):
    """A SLURM allocation of dask workers (``build --cluster slurm``, dask-jobqueue).

    One job runs ``processes`` worker processes sharing its ``cores`` and ``memory_gib``;
    each worker declares its share of the memory as its ``MEMORY`` resource, so a node
    is placed only on a worker that can hold it. ``walltime`` is SLURM's
    ``[D-]HH:MM:SS``; ``job_extra_directives`` are extra ``#SBATCH`` options
    (``"--constraint=skylake"``), ``job_script_prologue`` shell lines run before the
    worker starts (``"module load python"``).
    """

    queue: Annotated[str, Field(min_length=1, pattern=r"^[A-Za-z0-9_.,-]+$")]
    account: Annotated[str, Field(min_length=1, pattern=r"^[A-Za-z0-9_.-]+$")] | None = None
    cores: Annotated[int, Field(ge=1, le=1024)] = 16
    processes: Annotated[int, Field(ge=1, le=1024)] = 1
    memory_gib: PositiveFloat = 64.0
    walltime: Annotated[str, Field(pattern=r"^(\d+-)?\d{1,3}:[0-5]\d:[0-5]\d$")] = "04:00:00"
    jobs: Annotated[int, Field(ge=1, le=10000)] = 1
    job_extra_directives: tuple[str, ...] = ()
    job_script_prologue: tuple[str, ...] = ()
    local_directory: str | None = None
    interface: str | None = None

    @model_validator(mode="after")
    def _processes_fit(self) -> Slurm:
        if self.processes > self.cores:
            raise ValueError(
                f"processes ({self.processes}) must not exceed cores ({self.cores}): "
                "each worker process needs at least one core"
            )
        return self


class Compute(Frozen):
    """Numerical precision and dask execution options."""

    dtype: Literal["float32", "float64"] = "float64"
    scheduler_address: str | None = None
    n_workers: Annotated[int, Field(ge=1, le=1024)] = 2
    threads_per_worker: Annotated[int, Field(ge=1, le=256)] = 1
    #: Memory budget of a build [GiB]: a plan whose largest stage needs more is refused
    #: before anything runs (default ``None``: the machine's available memory).
    memory_limit_gib: PositiveFloat | None = None
    #: The SLURM allocation ``build --cluster slurm`` asks for (``None``: not configured).
    slurm: Slurm | None = None


# ----------------------------------------------------------- mis-registration (SPRINT)

MisregParameter = Literal[
    "shift_x", "shift_y", "rotation", "magnification", "anamorphosis_0", "anamorphosis_45"
]


#: Model error of a SPRINT pair estimate, per parameter, as DM displacement [pitch]: the
#: bias between the estimator's closed-form model and the runner's independent one
#: (measured on mini's M4 over random mis-registrations, tests/integration/
#: test_sprint_coverage.py), added to each pair's covariance.
MODEL_BIAS_PITCH: dict[MisregParameter, float] = {
    "shift_x": 3e-4, "shift_y": 3e-4, "rotation": 1e-3, "magnification": 2.5e-3,
    "anamorphosis_0": 2.5e-3, "anamorphosis_45": 2.5e-3}  # fmt: skip


class MisregistrationEstimation(Frozen):
    """SPRINT-style estimation of DM/WFS mis-registrations and when it triggers a rebuild.

    ``probe_modes`` maps a DM name to its probe modes, Noll-like 1-based indices into the
    DM's controlled modal basis (a DM not named gets the automatic choice of
    :mod:`morfeo_calib.misregistration.probes`).
    Displacements are expressed in units of the DM's actuator pitch: the largest
    displacement of an actuator inside the DM's meta-pupil between two mis-registrations
    (:func:`morfeo_calib.misregistration.metric.displacement_pitch`). ``build`` applies the
    latest valid ``misregistration`` product of the store when it differs from the
    geometry in use by more than ``update_threshold_pitch`` (default 1/10 of a pitch).

    Verdict (:mod:`morfeo_calib.misregistration.verdict`): the fit's χ²/dof against the
    stated noise, each element's variance floored by ``model_error_floor`` × the RMS of
    its probe's model column (the runner's model error), must stay within
    ``max_chi2_sigma`` standard deviations of 1 (``1 + k·√(2/dof)``); every probe's
    signal (its gain × model norm over its noise) must reach ``min_probe_snr``; elements
    beyond ``huber_sigma`` are down-weighted (Huber IRLS) and any beyond
    ``max_outlier_sigma`` makes the estimate invalid; pairs are combined with a
    systematic floor of ``pair_floor_pitch`` of DM displacement per parameter and must
    agree within ``max_chi2_sigma``. ``model_bias_pitch``: the model error of a pair
    estimate per parameter (DM displacement in pitch; shifts ``b·pitch``, the others
    ``b·pitch/r_max``), added in quadrature to the noise covariance of every pair — the
    1σ of a noise-free measurement. ``build`` applies an estimate only when it is valid
    and every DM's 1σ displacement is below ``max_std_fraction × update_threshold_pitch``.
    ``estimate_wfs_pupils`` fits the WFS pupil terms in the MCAO combination (default
    off: the pupils are held by pupil-image control).
    """

    parameters: tuple[MisregParameter, ...] = ("shift_x", "shift_y", "rotation", "magnification")
    probe_modes: dict[str, tuple[Annotated[int, Field(ge=1)], ...]] = Field(default_factory=dict)
    max_iterations: Annotated[int, Field(ge=1, le=200)] = 20
    max_recentrings: Annotated[int, Field(ge=0, le=20)] = 4
    recentre_beyond_pitch: PositiveFloat = 0.1
    convergence_pitch: PositiveFloat = 1e-4
    capture_range_pitch: PositiveFloat = 1.5
    min_signal_correlation: Annotated[float, Field(gt=0, lt=1)] = 0.5
    update_threshold_pitch: PositiveFloat = 0.1
    model_error_floor: Annotated[float, Field(ge=0, lt=1)] = 0.03
    max_chi2_sigma: PositiveFloat = 5.0
    min_probe_snr: PositiveFloat = 5.0
    huber_sigma: PositiveFloat = 3.0
    max_outlier_sigma: PositiveFloat = 8.0
    pair_floor_pitch: Annotated[float, Field(ge=0)] = 0.01
    model_bias_pitch: dict[MisregParameter, Annotated[float, Field(ge=0, le=1)]] = Field(
        default_factory=lambda: dict(MODEL_BIAS_PITCH)
    )
    max_std_fraction: Annotated[float, Field(gt=0, le=1)] = 0.5
    estimate_wfs_pupils: bool = False


# ---------------------------------------------------------- pupil-image registration

PupilParameter = Literal["shift_x", "shift_y", "magnification", "anamorphosis_0", "anamorphosis_45"]


class PupilEstimation(Frozen):
    """Fit of each WFS's pupil registration from subaperture flux maps (``pupil
    estimate``; :mod:`morfeo_calib.pupil`; seed Sec. "WFS Pupil Image Control").

    ``parameters`` are fitted (the others held at zero) with the flux scale. A WFS's
    estimate is valid when the fit converged, its χ²/dof against the stated noise is
    within ``max_chi2_sigma`` standard deviations of 1 (``1 + k·√(2/dof)``) and its 1σ
    edge displacement (:func:`morfeo_calib.pupil.product.edge_displacement_subap`) is at
    most ``max_std_subap``. ``build`` applies the newest ``pupil_registration`` product's
    valid estimates for the WFSs whose pupil-edge image moves by more than
    ``update_threshold_subap`` subapertures from the configured registration.
    """

    parameters: tuple[PupilParameter, ...] = (
        "shift_x", "shift_y", "magnification", "anamorphosis_0", "anamorphosis_45")  # fmt: skip
    max_chi2_sigma: PositiveFloat = 5.0
    max_std_subap: PositiveFloat = 0.01
    update_threshold_subap: PositiveFloat = 0.02


# ------------------------------------------------------------------ validation gate


#: The degraded-pattern settings of ``validation``, left out of dumps at their defaults.
_DEGRADED_FIELDS = (
    "degraded_patterns",
    "degraded_steps",
    "max_degraded_model_residual_ratio",
    "max_degraded_two_missing_model_residual_ratio",
)


class Validation(Frozen):
    """Thresholds and run length of the closed-loop validation gate (``validate``).

    The numbers behind the defaults are in :mod:`morfeo_calib.runner.gate`.
    ``true_dm_misregistration`` is the runner's *true* placement of named DMs (the
    simulated telescope); a DM not named is truly where ``dms[i].misregistration`` says.
    """

    steps: Annotated[int, Field(ge=20, le=1_000_000)] = 400
    settle_frames: Annotated[int, Field(ge=0)] | None = None
    max_field_residual_ratio: PositiveFloat = 0.85
    min_field_strehl: Fraction = 0.02
    max_command_growth: PositiveFloat = 2.0
    max_residual_growth: PositiveFloat = 2.0
    max_dm_interaction_mismatch: PositiveFloat = 0.06
    #: Limit on the worst mode's ‖S‖∞ of every loop the products close (the
    #: multivariable loop analysis, :mod:`morfeo_calib.control.multivariable`).
    max_sensitivity_peak: Annotated[float, Field(gt=1)] = 2.0
    max_field_tip_tilt_ratio: PositiveFloat = 1.0
    #: Paired reference (runner/reference.py): the products' field residual over that of
    #: the runner's own reconstructor on the same screens, and its Tikhonov weight.
    paired_reference: bool = True
    max_reference_residual_ratio: PositiveFloat = 1.5
    #: The products' static reconstructor against the runner's MMSE optimum in the same
    #: modes, by their expected field residual under the runner's statistics. The correct
    #: products' ratio depends on the configuration's reconstruction model and the
    #: elevation, not the seed (bench/results/gate_model_ratio.json: mini 1.256 – 1.330
    #: from 30° to 85°); a threshold between its maximum and 1.1 × its minimum rejects
    #: every product 10 % worse at every elevation. Recalibrate it for a new configuration
    #: with ``python -m bench.run gate_model_ratio``.
    max_reference_model_residual_ratio: PositiveFloat = 1.355
    #: The pattern run (runner/pattern_checks.py), opt-in: every LO validity pattern forced
    #: for this many HO frames (0, the default: no pattern run; 30 exercises all seven on
    #: mini), each segment's tip-tilt on its fast sensors over the uncorrected at most this.
    lo_pattern_segment_frames: Annotated[int, Field(ge=0)] = 0
    max_lo_pattern_tip_tilt_ratio: PositiveFloat = 2.0
    #: The Ref loop's accelerated step response (runner/ref_step.py): four short runs
    #: (Ref loop on/off × an LGS-path astigmatism on/off) that measure its sign and gain.
    ref_step_check: bool = True
    #: The degraded command matrices (runner/degraded_checks.py, runner/degraded_loop.py):
    #: every stored LGS validity pattern is checked algebraically and against the runner's
    #: own model; these patterns also run in closed loop with their WFSs inhibited
    #: (``rotate``: one one-LGS-missing pattern per run, the seed's, so that a campaign
    #: of seeds runs each; ``one_missing``: every one-missing pattern; ``all``; ``none``),
    #: for ``degraded_steps`` frames each (default: ``steps``); the model ratio of each
    #: pattern at most ``max_degraded_model_residual_ratio`` (one LGS missing) or
    #: ``max_degraded_two_missing_model_residual_ratio`` (two; numbers in runner/gate.py).
    degraded_patterns: Literal["rotate", "one_missing", "all", "none"] = "rotate"
    degraded_steps: Annotated[int, Field(ge=20, le=1_000_000)] | None = None
    max_degraded_model_residual_ratio: PositiveFloat = 1.355
    max_degraded_two_missing_model_residual_ratio: PositiveFloat = 1.55
    reference_tikhonov: PositiveFloat = 1e-2
    #: The runner's sampling: pupil pixel D / (oversampling · pupil_samples); 1 halves
    #: the linear sampling (about a quarter of the memory of 2) for a full-scale gate.
    oversampling: Annotated[int, Field(ge=1, le=4)] = 2
    #: LGS-only disturbances of the gate's run: uplink tip-tilt jitter, RMS per axis and
    #: per LGS [arcsec] (white, frame to frame), and a differential sodium-altitude ramp
    #: [m] reached at the end of the run (LGS i at (i/(n−1) − 1/2) of it).
    lgs_jitter_rms_arcsec: NonNegFloat = 0.05
    sodium_differential_m: NonNegFloat = 10.0
    true_dm_misregistration: dict[str, DMMisregistration] = Field(default_factory=dict)
    #: The runner's *true* pupil image on the lenslets of named WFSs (the simulated
    #: telescope); a WFS not named is truly as ``wfs[i].pupil_registration`` says.
    true_wfs_pupil: dict[str, PupilRegistration] = Field(default_factory=dict)

    @model_serializer(mode="wrap")
    def _omit_empty_pupil_truth(self, handler):
        # Left out of dumps when empty: configurations without it keep their keys.
        out = handler(self)
        if isinstance(out, dict) and not self.true_wfs_pupil:
            out.pop("true_wfs_pupil", None)
        if isinstance(out, dict) and self.ref_step_check:
            out.pop("ref_step_check", None)
        if isinstance(out, dict):  # the degraded pass's settings, left out at their defaults
            for name in _DEGRADED_FIELDS:
                if name in out and getattr(self, name) == Validation.model_fields[name].default:
                    out.pop(name)
        return out


# ------------------------------------------------------------------- update schedule


class Schedule(Frozen):
    """Elevation- and time-indexed matrix updates (seed Sec. "Reconstruction Reference
    System and Matrix Updates"; :mod:`morfeo_calib.schedule`, docs/schedule.md).

    * ``ho_threshold_pitch``: an HO node is valid while the largest actuator displacement
      at the meta-pupil edge (post-focal DM rotation + LGS footprint expansion) stays
      below this fraction of the plane's pitch (DM actuators, reconstruction-layer grids).
    * ``lo_tilt_error``: LO node spacing, the tip-tilt cross-coupling ``sin(Δρ)`` of the
      field rotation Δρ (seed: 2 % → 1.15°).
    * ``ref_threshold_subap``: Ref node spacing, the rotation that moves the pupil edge by
      this fraction of a Ref subaperture (seed: 1/10).
    * ``post_focal_dms``: the DMs inside MORFEO (rotating with the Nasmyth platform
      relative to the de-rotated LGS WFS); ``None``: every DM but the first (M4).
    * ``pfdm_reference_elevation_deg``: elevation at which the post-focal DMs sit as
      configured (``dms[i].misregistration``): their rotation is
      ``nasmyth_sign · (elevation − reference)``.
    * ``min_elevation_deg``: lowest elevation a plan observes at (the horizon limit).
    * ``sun_elevation_deg``: the Sun below this is night (−18°: astronomical darkness).
    * ``ho_node_step_deg`` / ``lo_node_step_deg`` / ``ref_node_step_deg``: node grid
      spacings (elevation; field rotation); ``None`` takes the largest spacing the
      thresholds allow, a coarser one is refused.
    * ``time_step_s``: sampling of the timeline (node switch times are interpolated).
    """

    ho_threshold_pitch: PositiveFloat = 0.1
    lo_tilt_error: Annotated[float, Field(gt=0, lt=1)] = 0.02
    ref_threshold_subap: PositiveFloat = 0.1
    post_focal_dms: tuple[str, ...] | None = None
    pfdm_reference_elevation_deg: Annotated[float, Field(ge=0, le=90)] = 90.0
    nasmyth_sign: Literal[1, -1] = 1
    min_elevation_deg: Annotated[float, Field(gt=10, lt=90)] = 30.0
    sun_elevation_deg: Annotated[float, Field(ge=-30, le=0)] = -18.0
    ho_node_step_deg: PositiveFloat | None = None
    lo_node_step_deg: PositiveFloat | None = None
    ref_node_step_deg: PositiveFloat | None = None
    time_step_s: Annotated[float, Field(gt=0, le=600)] = 2.0


# ------------------------------------------------------------------------------ NCPA


class LGSNCPATerm(Frozen):
    """One Zernike mode (Noll ``noll``, pupil plane, unit-disc normalisation over the
    telescope diameter) of the LGS-path NCPA/flexure as a smooth function of the axes
    (:mod:`morfeo_calib.ncpa.model`), in nm RMS:

    ``a = constant + elevation_cos·cos(el) + elevation_sin·sin(el)
    + derotation_cos·cos(k·ρ) + derotation_sin·sin(k·ρ)
    + sodium_per_km·(h − h₀)·h₀/(h·1 km)``

    with ``el`` the elevation, ``ρ`` the derotation angle, ``k`` = ``derotation_order``,
    ``h`` the sodium mean altitude and ``h₀`` = ``lgs.sodium_altitude_m`` (the 1/h form
    of a refocus, linear near ``h₀``). Tip, tilt and focus (Noll < 5) are the LO loop's
    (the LGS slopes are TTF-filtered), hence ``noll ≥ 5``.
    """

    noll: Annotated[int, Field(ge=5, le=231)]
    constant_nm: Finite = 0.0
    elevation_cos_nm: Finite = 0.0
    elevation_sin_nm: Finite = 0.0
    derotation_order: Annotated[int, Field(ge=0, le=12)] = 1
    derotation_cos_nm: Finite = 0.0
    derotation_sin_nm: Finite = 0.0
    sodium_per_km_nm: Finite = 0.0


class RefNCPATerm(Frozen):
    """One Zernike mode (Noll ``noll``, pupil plane) of the differential NCPA seen by an
    NGS at field position (x, y) of the relay optics, relative to the science field
    centre, as a polynomial of ``u = x / r_tech``, ``v = y / r_tech`` (``r_tech`` half the
    technical field), in nm RMS: ``c_x·u + c_y·v + c_xx·u² + c_xy·u·v + c_yy·v²``
    (no constant: zero at the field centre by definition)."""

    noll: Annotated[int, Field(ge=5, le=231)]
    x_nm: Finite = 0.0
    y_nm: Finite = 0.0
    xx_nm: Finite = 0.0
    xy_nm: Finite = 0.0
    yy_nm: Finite = 0.0


class NCPAUpdate(Frozen):
    """Robust per-cell fit of LUT entries from Ref telemetry (:mod:`morfeo_calib.ncpa.update`).

    A sample counts once ``converged_after_s`` have passed since its observation's first
    sample (the Ref loop's plateau, seed: 20–30 s) and when flagged converged. A cell is
    updated from at least ``min_observations`` observations; an observation deviating
    from the cell median by more than ``outlier_sigma`` robust standard deviations
    (1.4826·MAD per basis coefficient, floored by the pooled figure) in any coefficient is
    rejected. An update whose largest change over the updated cells is below
    ``min_change_nm`` (RMS over the basis) is not issued.
    """

    converged_after_s: NonNegFloat = 30.0
    min_observations: Annotated[int, Field(ge=2, le=100000)] = 5
    outlier_sigma: PositiveFloat = 5.0
    min_change_nm: NonNegFloat = 2.0


class RefGainTable(Frozen):
    """Nodes and disturbance model of the Ref gain look-up table (:mod:`morfeo_calib.ncpa.gain`).

    Per Ref mode: ``tiqsa_rms_nm`` and ``tiqsa_corner_hz`` describe the turbulence
    residual the Ref WFS sees at low frequency (first-order low-pass PSD);
    ``ncpa_drift_nm_per_s`` the drift rate of the NCPA the loop must track.
    ``max_tiqsa_leak_nm`` is the threshold on the turbulence printed into the offsets.
    """

    r_magnitudes: tuple[Finite, ...] = (12.0, 14.0, 16.0, 17.0, 18.0, 19.0, 20.0, 21.0)
    frame_rates_hz: tuple[PositiveFloat, ...] = (100.0, 83.33333333333333, 41.666666666666664,
                                                 20.0, 13.88888888888889)  # fmt: skip
    tiqsa_rms_nm: NonNegFloat = 20.0
    tiqsa_corner_hz: PositiveFloat = 0.1
    ncpa_drift_nm_per_s: NonNegFloat = 0.05
    max_tiqsa_leak_nm: PositiveFloat = 5.0


class NCPAValidation(Frozen):
    """The gate's NCPA check (:func:`morfeo_calib.runner.ncpa_checks.gate_ncpa`): the runner's
    truth carries the configured NCPA at this condition; the gate reports the science-path
    NCPA residual uncorrected, at preset and after the (sped-up) Ref loop, and checks the
    preset's against ``max_preset_residual_ratio`` of the uncorrected one."""

    elevation_deg: Annotated[float, Field(gt=10, le=90)] = 57.0
    derotation_deg: Finite = 100.0
    sodium_altitude_m: PositiveFloat = 92000.0
    asterism_rotation_deg: Finite = 0.0
    max_preset_residual_ratio: PositiveFloat = 0.2
    steps: Annotated[int, Field(ge=50, le=100000)] = 300
    ref_steps: Annotated[int, Field(ge=50, le=100000)] = 600
    ref_speedup: PositiveFloat = 50.0


class NCPA(Frozen):
    """NCPA look-up tables, truth-sensing presets and the Ref gain table (seed Sec.
    "Truth Sensing" and "Gain Scheduling"; docs/ncpa.md).

    The LGS-path LUT is tabulated over ``elevation_nodes_deg`` × derotation angles
    ``0, step, …, 360 − step`` (periodic) × ``sodium_altitude_nodes_m``, in the Zernike
    basis Noll 5…``basis_max_noll``. A preset outside the elevation or sodium nodes by
    more than the margin is refused; within the margin the edge value is used.
    A preset whose LGS modal offset or any Ref offset exceeds ``max_preset_rms_nm`` RMS
    is refused. The LGS source is the model ``lgs_terms`` or a measured HDF5/FITS table
    ``lgs_table_path`` pinned by its ``lgs_table_sha256`` (:mod:`morfeo_calib.ncpa.measured`;
    its axes replace the nodes). The preset's HO modal offsets are ``Mc·s`` with the store's command
    matrix of this configuration at the elevation node nearest the preset's, when one lies
    within ``command_matrix_tolerance_deg`` (else the LUT's pupil-DM fit).
    """

    elevation_nodes_deg: tuple[Annotated[float, Field(gt=10, le=90)], ...] = (
        30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0)  # fmt: skip
    derotation_step_deg: Annotated[float, Field(gt=0, le=180)] = 15.0
    sodium_altitude_nodes_m: tuple[PositiveFloat, ...] = (80e3, 85e3, 90e3, 95e3, 100e3)
    elevation_margin_deg: NonNegFloat = 2.0
    sodium_margin_m: NonNegFloat = 2000.0
    basis_max_noll: Annotated[int, Field(ge=5, le=231)] = 21
    lgs_terms: tuple[LGSNCPATerm, ...] = ()
    lgs_table_path: ConfigFile | None = None  # relative: to the configuration file's folder
    lgs_table_sha256: Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")] | None = None
    ref_terms: tuple[RefNCPATerm, ...] = ()
    max_preset_rms_nm: PositiveFloat = 300.0
    command_matrix_tolerance_deg: NonNegFloat = 5.0
    update: NCPAUpdate = NCPAUpdate()
    ref_gain: RefGainTable = RefGainTable()
    validation: NCPAValidation | None = None


# ------------------------------------------------------------------------ the system


class SystemConfig(Frozen):
    """One MORFEO system description; the root of a YAML configuration file."""

    name: Annotated[str, Field(min_length=1)]
    description: str = ""
    telescope: Telescope = Telescope()
    site: Site = Site()
    atmosphere: Atmosphere
    reconstruction: tuple[ReconstructionLayer, ...] = Field(min_length=1)
    lgs: LGSAsterism = LGSAsterism()
    ngs: tuple[NaturalGuideStar, ...] = ()
    wfs: tuple[WavefrontSensor, ...] = Field(min_length=1)
    ngs_centroiding: NGSCentroiding = NGSCentroiding()
    dms: tuple[DeformableMirror, ...] = Field(min_length=1)
    projection: Projection = Projection()
    loops: Loops = Loops()
    compute: Compute = Compute()
    misregistration: MisregistrationEstimation = MisregistrationEstimation()
    validation: Validation = Validation()
    schedule: Schedule = Schedule()
    ncpa: NCPA = NCPA()
    pupil: PupilEstimation = PupilEstimation()

    @model_serializer(mode="wrap")
    def _omit_default_pupil_estimation(self, handler):
        # Left out of dumps when default: configurations without it keep their hashes.
        out = handler(self)
        if isinstance(out, dict) and self.pupil == PupilEstimation():
            out.pop("pupil", None)
        if isinstance(out, dict) and self.ngs_centroiding == NGSCentroiding():
            out.pop("ngs_centroiding", None)
        return out
