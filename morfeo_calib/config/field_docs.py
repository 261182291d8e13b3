"""One sentence per configuration field: the descriptions of the JSON Schema and of
``config show --fields``.

Keys are ``"<Model>.<field>"`` for the models of :mod:`morfeo_calib.config.models`; the
unit is the one of the field's name suffix (``_m`` metres, ``_deg`` degrees, ``_arcsec``
arcseconds, ``_nm`` nanometres, ``_hz`` hertz, ``_s`` seconds, ``_gib`` GiB, ``_e``
electrons, ``_pitch`` / ``_subap`` fractions of an actuator pitch / a subaperture) and is
repeated in the text. The descriptions live beside the models, not in them, so that a
changed wording never touches a model (product keys hash the configuration's dump, not
its documentation); :func:`missing_descriptions` lists the fields without one (a test
keeps it empty).
"""

from __future__ import annotations

import inspect

from pydantic import BaseModel

FIELD_DOCS: dict[str, str] = {
    # ---------------------------------------------------------------- telescope, site
    "Telescope.diameter_m": "Pupil diameter [m] (ELT: 38.5).",
    "Telescope.obstruction_ratio": "Central obstruction diameter over the pupil diameter.",
    "Telescope.n_spiders": "Number of spider arms across the pupil.",
    "Telescope.spider_width_m": "Width of each spider arm in the pupil [m].",
    "Telescope.spider_angle_deg": "Position angle of the first spider arm [deg].",
    "Telescope.pupil_samples": "Pupil samples across the diameter of the optical model.",
    "Telescope.technical_fov_arcsec": "Diameter of the technical field [arcsec]; it sets "
    "the meta-pupils of the DMs and reconstruction layers.",
    "Telescope.science_fov_arcsec": "Diameter of the science field [arcsec].",
    "Site.latitude_deg": "Geodetic latitude of the site [deg], positive north.",
    "Site.longitude_deg": "Geodetic longitude of the site [deg], positive east.",
    "Site.altitude_m": "Altitude of the site above sea level [m].",
    # ------------------------------------------------------------------ atmosphere
    "Atmosphere.seeing_arcsec": "Seeing FWHM at zenith at the reference wavelength "
    "[arcsec]; give it or r0_m, not both.",
    "Atmosphere.r0_m": "Fried parameter at zenith at the reference wavelength [m]; give "
    "it or seeing_arcsec, not both.",
    "Atmosphere.reference_wavelength_nm": "Wavelength at which seeing / r0 are given [nm].",
    "Atmosphere.outer_scale_m": "Von Kármán outer scale L0 [m].",
    "Atmosphere.zenith_angle_deg": "Default zenith angle of the derived geometry [deg].",
    "Atmosphere.heights_m": "Turbulent layer heights above the site, vertical [m].",
    "Atmosphere.cn2_fractions": "Fraction of the integrated Cn² in each layer (sum 1).",
    "Atmosphere.wind_speed_m_s": "Wind speed of each layer [m/s].",
    "Atmosphere.wind_direction_deg": "Wind direction of each layer [deg].",
    # --------------------------------------------------------- reconstruction layers
    "ReconstructionLayer.distance_m": "Distance of the layer along the line of sight [m].",
    "ReconstructionLayer.n_modes": "Number of controlled modes of the layer.",
    "ReconstructionLayer.first_mode": "Index (Noll-like, 1-based) of the first "
    "controlled mode of the layer's basis.",
    "ReconstructionLayer.pitch_m": "Pitch of the layer's zonal grid [m].",
    # ------------------------------------------------------------------ guide stars
    "LGSAsterism.radius_arcsec": "Radius of the LGS asterism [arcsec].",
    "LGSAsterism.position_angles_deg": "Position angle of each LGS [deg]; LGS k is LGS{k+1}.",
    "LGSAsterism.sodium_altitude_m": "Mean altitude of the sodium layer above the site [m].",
    "LGSAsterism.sodium_thickness_m": "FWHM thickness of the sodium layer [m] (spot elongation).",
    "LGSAsterism.wavelength_nm": "Laser wavelength [nm].",
    "LGSAsterism.launch_radius_m": "Radius of the launch positions in the pupil [m].",
    "LGSAsterism.launch_position_angles_deg": "Position angle of each launch telescope "
    "[deg]; default the beacons' own (side launch).",
    "LGSAsterism.photons_per_m2_per_s": "LGS return flux at the telescope [photons m⁻² s⁻¹].",
    "NaturalGuideStar.name": "Name of the NGS (a WFS's source refers to it).",
    "NaturalGuideStar.radius_arcsec": "Distance of the NGS from the field centre [arcsec].",
    "NaturalGuideStar.position_angle_deg": "Position angle of the NGS [deg].",
    "NaturalGuideStar.magnitudes": "Magnitude per photometric band (V, R, I, J, H, K).",
    # ---------------------------------------------------------------------- sensors
    "PupilRegistration.shift_x_subap": "Pupil-image shift along the lenslet u axis [subapertures].",
    "PupilRegistration.shift_y_subap": "Pupil-image shift along the lenslet v axis [subapertures].",
    "PupilRegistration.magnification": "Pupil-image magnification error (0: nominal).",
    "PupilRegistration.anamorphosis_0": "Pupil-image anamorphosis along the lenslet axes.",
    "PupilRegistration.anamorphosis_45": "Pupil-image anamorphosis at 45° to the lenslet axes.",
    "WavefrontSensor.name": "Name of the WFS (products and telemetry refer to it).",
    "WavefrontSensor.kind": "lgs (HO, on a laser), lo (NGS tip-tilt/focus) or ref "
    "(NGS truth sensor).",
    "WavefrontSensor.source": "Guide star observed: LGS1… or an NGS name.",
    "WavefrontSensor.n_subap": "Subapertures across the pupil (1: full aperture).",
    "WavefrontSensor.fov_arcsec": "Field stop of a subaperture [arcsec].",
    "WavefrontSensor.pixels_per_subap": "Detector pixels across a subaperture.",
    "WavefrontSensor.pixel_scale_arcsec": "Angular size of a detector pixel [arcsec].",
    "WavefrontSensor.wavelength_nm": "Sensing wavelength [nm].",
    "WavefrontSensor.band": "Photometric band of the NGS magnitude used for the flux.",
    "WavefrontSensor.frame_rate_hz": "Frame rate of the WFS [Hz].",
    "WavefrontSensor.lenslet_rotation_deg": "Rotation of the lenslet array on the pupil [deg].",
    "WavefrontSensor.illumination_threshold": "Smallest illuminated fraction of a valid "
    "subaperture.",
    "WavefrontSensor.read_noise_e": "Detector read noise [e⁻ RMS per pixel].",
    "WavefrontSensor.throughput": "Optical and detector throughput to the WFS.",
    "WavefrontSensor.pupil_registration": "Pupil image on the lenslets (shift, "
    "magnification, anamorphosis).",
    # -------------------------------------------------------------------------- DMs
    "InfluenceFunction.kind": "gaussian (coupling) or file (HDF5 influence functions).",
    "InfluenceFunction.coupling": "Gaussian influence at the neighbouring actuator.",
    "InfluenceFunction.path": "HDF5 file of influence functions (kind file).",
    "DMMisregistration.shift_x_m": "DM shift along x in the DM plane [m].",
    "DMMisregistration.shift_y_m": "DM shift along y in the DM plane [m].",
    "DMMisregistration.rotation_deg": "DM rotation [deg].",
    "DMMisregistration.magnification": "DM magnification error (0: nominal).",
    "DMMisregistration.anamorphosis_0": "DM anamorphosis along the axes.",
    "DMMisregistration.anamorphosis_45": "DM anamorphosis at 45° to the axes.",
    "DeformableMirror.name": "Name of the DM (M4, DM1, …).",
    "DeformableMirror.conjugation_m": "Conjugation distance along the line of sight [m].",
    "DeformableMirror.pitch_m": "Actuator pitch projected on the conjugate plane [m].",
    "DeformableMirror.influence": "Actuator influence function.",
    "DeformableMirror.n_modes": "Number of controlled modes of the DM.",
    "DeformableMirror.first_mode": "Index (Noll-like, 1-based) of the first controlled mode.",
    "DeformableMirror.modal_basis": "Modal basis of the DM: kl, zonal or zernike.",
    "DeformableMirror.misregistration": "Known mis-registration of the DM (a SPRINT "
    "estimate supersedes it).",
    "DeformableMirror.actuator_selection": "Which grid actuators are kept: centre or influence.",
    "DeformableMirror.actuator_min_influence": "Influence threshold of the influence "
    "selection (fraction of the peak).",
    "DeformableMirror.actuator_positions_m": "Explicit actuator centres (x, y) [m] on the "
    "pitch lattice.",
    # ------------------------------------------------------------------- projection
    "DirectionRing.radius_arcsec": "Radius of the ring of directions [arcsec].",
    "DirectionRing.n_directions": "Directions on the ring, uniformly spaced.",
    "DirectionRing.weight_per_direction": "Projection weight of each direction.",
    "DirectionRing.start_angle_deg": "Position angle of the first direction [deg].",
    "Projection.field": "Seed Table 4 configuration: large_science_fov, "
    "small_science_fov or custom (rings).",
    "Projection.rings": "Rings of directions of a custom projection.",
    "Projection.tikhonov_relative": "Tikhonov weight relative to the largest eigenvalue "
    "of the normal matrix.",
    # ------------------------------------------------------------------------ loops
    "Integrator.kind": "integrator.",
    "Integrator.gain": "Integrator gain.",
    "Integrator.leak": "Leak factor (1: pure integrator).",
    "IIRFilter.kind": "iir.",
    "IIRFilter.gain": "Overall gain of the IIR filter.",
    "IIRFilter.zeros": "Zeros of H(z) in the z plane.",
    "IIRFilter.poles": "Poles of H(z) in the z plane.",
    "Loop.rate_hz": "Loop rate [Hz].",
    "Loop.delay_frames": "Total latency in frames of the loop rate (fractional allowed).",
    "Loop.controller": "Controller of the loop (integrator or iir).",
    "Loop.closure_ramp_frames": "Frames over which the gain ramps from 0 at closure.",
    "HOLoop.law": "HO control law: integrator or polc (pseudo-open loop).",
    "LOLoop.focus_controller": "Controller of the LO modes other than tip-tilt.",
    "LOLoop.tracking_gain": "Offset-integrator gain of the multirate complementary "
    "filter, per LO cycle.",
    "Loops.ho": "High-order loop (LGS WFSs to the DMs).",
    "Loops.lo": "Low-order loop (NGS tip-tilt and focus).",
    "Loops.ref": "Reference (truth-sensing) loop.",
    "Loops.allow_sensitivity_violation": "Accept loops whose ‖S‖∞ exceeds the ESO limit.",
    # ---------------------------------------------------------------------- compute
    "Slurm.queue": "SLURM partition.",
    "Slurm.account": "SLURM account charged.",
    "Slurm.cores": "Cores per SLURM job.",
    "Slurm.processes": "dask worker processes per job.",
    "Slurm.memory_gib": "Memory per SLURM job [GiB].",
    "Slurm.walltime": "Wall time per job, [D-]HH:MM:SS.",
    "Slurm.jobs": "Number of SLURM jobs.",
    "Slurm.job_extra_directives": "Extra #SBATCH options.",
    "Slurm.job_script_prologue": "Shell lines run before the worker starts.",
    "Slurm.local_directory": "Worker scratch directory on the node.",
    "Slurm.interface": "Network interface of the workers.",
    "Compute.dtype": "Floating-point precision of the products.",
    "Compute.scheduler_address": "Address of a running dask scheduler (none: local).",
    "Compute.n_workers": "Local dask worker processes.",
    "Compute.threads_per_worker": "Threads per local worker.",
    "Compute.memory_limit_gib": "Memory budget of a build [GiB] (none: available memory).",
    "Compute.slurm": "SLURM allocation of build --cluster slurm.",
    # ------------------------------------------------------------ mis-registration
    "MisregistrationEstimation.parameters": "Mis-registration parameters SPRINT fits.",
    "MisregistrationEstimation.probe_modes": "Probe modes per DM name (1-based modal indices).",
    "MisregistrationEstimation.max_iterations": "Gauss-Newton iterations per estimate.",
    "MisregistrationEstimation.max_recentrings": "Model recentrings on the current estimate.",
    "MisregistrationEstimation.recentre_beyond_pitch": "Recentre the model beyond this "
    "displacement [actuator pitch].",
    "MisregistrationEstimation.convergence_pitch": "Converged when a step moves less "
    "[actuator pitch].",
    "MisregistrationEstimation.capture_range_pitch": "Largest displacement the estimator "
    "accepts [actuator pitch].",
    "MisregistrationEstimation.min_signal_correlation": "Smallest correlation of measured "
    "and model signals.",
    "MisregistrationEstimation.update_threshold_pitch": "Rebuild when an estimate moves a "
    "DM by more [actuator pitch].",
    "MisregistrationEstimation.model_error_floor": "Model error floor, fraction of a "
    "probe's model RMS.",
    "MisregistrationEstimation.max_chi2_sigma": "χ² acceptance in standard deviations "
    "of its distribution.",
    "MisregistrationEstimation.min_probe_snr": "Smallest signal-to-noise of a probe.",
    "MisregistrationEstimation.huber_sigma": "Huber down-weighting beyond this many σ.",
    "MisregistrationEstimation.max_outlier_sigma": "An element beyond this many σ "
    "invalidates the estimate.",
    "MisregistrationEstimation.pair_floor_pitch": "Systematic floor of pair combination "
    "[actuator pitch].",
    "MisregistrationEstimation.model_bias_pitch": "Model error of a pair estimate per "
    "parameter, added to its noise covariance [actuator pitch].",
    "MisregistrationEstimation.max_std_fraction": "Largest 1σ displacement applied, as a "
    "fraction of the update threshold.",
    "MisregistrationEstimation.estimate_wfs_pupils": "Fit the WFS pupil terms too.",
    "PupilEstimation.parameters": "Pupil-registration parameters fitted.",
    "PupilEstimation.max_chi2_sigma": "χ² acceptance in standard deviations.",
    "PupilEstimation.max_std_subap": "Largest 1σ edge displacement of a valid estimate "
    "[subapertures].",
    "PupilEstimation.update_threshold_subap": "Apply when the pupil edge moves by more "
    "[subapertures].",
    "NGSCentroiding.window_pixels": "Centroid window side per NGS WFS name [pixels] "
    "(unlisted: about two spot FWHM).",
    "NGSCentroiding.sky_mag_arcsec2": "Sky surface brightness per band [mag/arcsec²] of the "
    "NGS noise model.",
    # ------------------------------------------------------------------ validation
    "Validation.steps": "Closed-loop frames of the gate's run (HO rate).",
    "Validation.settle_frames": "Frames discarded before averaging (none: automatic).",
    "Validation.max_field_residual_ratio": "Largest field residual over open loop "
    "(tip-tilt removed).",
    "Validation.min_field_strehl": "Smallest K-band Strehl over the science field.",
    "Validation.max_command_growth": "Largest growth of the command norm over the run.",
    "Validation.max_residual_growth": "Largest growth of the field residual over the run.",
    "Validation.max_dm_interaction_mismatch": "Largest relative mismatch of D_DM with the "
    "runner's.",
    "Validation.max_sensitivity_peak": "Largest ‖S‖∞ of any loop mode.",
    "Validation.max_field_tip_tilt_ratio": "Largest field tip-tilt over open loop.",
    "Validation.paired_reference": "Run the paired MMSE reference.",
    "Validation.max_reference_residual_ratio": "Largest closed-loop residual over the "
    "paired reference's.",
    "Validation.max_reference_model_residual_ratio": "Largest model residual over the "
    "runner's MMSE optimum.",
    "Validation.lo_pattern_segment_frames": "Frames per forced LO validity pattern "
    "(0: no pattern run).",
    "Validation.max_lo_pattern_tip_tilt_ratio": "Largest tip-tilt ratio of a forced "
    "pattern segment.",
    "Validation.ref_step_check": "Run the Ref loop's accelerated step response.",
    "Validation.reference_tikhonov": "Tikhonov weight of the paired reference.",
    "Validation.oversampling": "Runner sampling over pupil_samples.",
    "Validation.lgs_jitter_rms_arcsec": "LGS uplink jitter RMS per axis [arcsec].",
    "Validation.sodium_differential_m": "Differential sodium altitude ramp [m].",
    "Validation.degraded_patterns": "Degraded LGS patterns run in closed loop: rotate, "
    "one_missing, all or none.",
    "Validation.degraded_steps": "Closed-loop frames of each degraded pattern's run "
    "(none: steps).",
    "Validation.max_degraded_model_residual_ratio": "Largest model residual over the "
    "runner's optimum with one LGS missing.",
    "Validation.max_degraded_two_missing_model_residual_ratio": "Largest model residual over "
    "the runner's optimum with two LGS missing.",
    "Validation.true_dm_misregistration": "The runner's true DM placement by DM name.",
    "Validation.true_wfs_pupil": "The runner's true pupil image by WFS name.",
    # -------------------------------------------------------------------- schedule
    "Schedule.ho_threshold_pitch": "HO node valid while the edge moves less [pitch].",
    "Schedule.lo_tilt_error": "LO node spacing as tip-tilt cross-coupling sin(Δρ).",
    "Schedule.ref_threshold_subap": "Ref node spacing: pupil-edge motion [Ref subapertures].",
    "Schedule.post_focal_dms": "DMs rotating with the Nasmyth platform (none: all but the first).",
    "Schedule.pfdm_reference_elevation_deg": "Elevation where post-focal DMs sit as "
    "configured [deg].",
    "Schedule.nasmyth_sign": "Sign of the post-focal DM rotation with elevation.",
    "Schedule.min_elevation_deg": "Lowest elevation observed [deg].",
    "Schedule.sun_elevation_deg": "Sun elevation below which it is night [deg].",
    "Schedule.ho_node_step_deg": "HO node spacing in elevation [deg] (none: largest allowed).",
    "Schedule.lo_node_step_deg": "LO node spacing in field rotation [deg].",
    "Schedule.ref_node_step_deg": "Ref node spacing in field rotation [deg].",
    "Schedule.time_step_s": "Timeline sampling [s].",
    # ------------------------------------------------------------------------ NCPA
    "LGSNCPATerm.noll": "Zernike mode (Noll index ≥ 5).",
    "LGSNCPATerm.constant_nm": "Constant term [nm RMS].",
    "LGSNCPATerm.elevation_cos_nm": "cos(elevation) term [nm RMS].",
    "LGSNCPATerm.elevation_sin_nm": "sin(elevation) term [nm RMS].",
    "LGSNCPATerm.derotation_order": "Angular order k of the derotation terms.",
    "LGSNCPATerm.derotation_cos_nm": "cos(k·derotation) term [nm RMS].",
    "LGSNCPATerm.derotation_sin_nm": "sin(k·derotation) term [nm RMS].",
    "LGSNCPATerm.sodium_per_km_nm": "Refocus term per km of sodium altitude [nm RMS].",
    "RefNCPATerm.noll": "Zernike mode (Noll index ≥ 5).",
    "RefNCPATerm.x_nm": "Coefficient of u = x / r_tech [nm RMS].",
    "RefNCPATerm.y_nm": "Coefficient of v = y / r_tech [nm RMS].",
    "RefNCPATerm.xx_nm": "Coefficient of u² [nm RMS].",
    "RefNCPATerm.xy_nm": "Coefficient of u·v [nm RMS].",
    "RefNCPATerm.yy_nm": "Coefficient of v² [nm RMS].",
    "NCPAUpdate.converged_after_s": "Samples count after this long in an observation [s].",
    "NCPAUpdate.min_observations": "Observations needed to update a LUT cell.",
    "NCPAUpdate.outlier_sigma": "Observation rejected beyond this many robust σ.",
    "NCPAUpdate.min_change_nm": "No update below this largest change [nm RMS].",
    "RefGainTable.r_magnitudes": "R magnitudes of the Ref gain table.",
    "RefGainTable.frame_rates_hz": "Ref WFS frame rates of the table [Hz].",
    "RefGainTable.tiqsa_rms_nm": "Low-frequency turbulence residual on the Ref WFS [nm RMS].",
    "RefGainTable.tiqsa_corner_hz": "Corner frequency of that residual [Hz].",
    "RefGainTable.ncpa_drift_nm_per_s": "NCPA drift rate the loop tracks [nm/s].",
    "RefGainTable.max_tiqsa_leak_nm": "Largest turbulence leak into the offsets [nm RMS].",
    "NCPAValidation.elevation_deg": "Elevation of the NCPA check [deg].",
    "NCPAValidation.derotation_deg": "Derotation angle of the NCPA check [deg].",
    "NCPAValidation.sodium_altitude_m": "Sodium altitude of the NCPA check [m].",
    "NCPAValidation.asterism_rotation_deg": "Asterism rotation of the NCPA check [deg].",
    "NCPAValidation.max_preset_residual_ratio": "Largest preset residual over the "
    "uncorrected NCPA.",
    "NCPAValidation.steps": "Closed-loop frames of the NCPA check.",
    "NCPAValidation.ref_steps": "Ref-loop frames of the NCPA check.",
    "NCPAValidation.ref_speedup": "Speed-up of the Ref loop in the check.",
    "NCPA.elevation_nodes_deg": "Elevation nodes of the LGS NCPA LUT [deg].",
    "NCPA.derotation_step_deg": "Derotation step of the LUT [deg] (periodic over 360°).",
    "NCPA.sodium_altitude_nodes_m": "Sodium altitude nodes of the LUT [m].",
    "NCPA.elevation_margin_deg": "Presets beyond the elevation nodes by more are refused [deg].",
    "NCPA.sodium_margin_m": "Presets beyond the sodium nodes by more are refused [m].",
    "NCPA.basis_max_noll": "Highest Noll index of the LUT basis (from 5).",
    "NCPA.lgs_terms": "Model of the LGS-path NCPA, one term per mode.",
    "NCPA.lgs_table_path": "Measured LGS NCPA table (HDF5/FITS), relative to the "
    "configuration file.",
    "NCPA.lgs_table_sha256": "SHA-256 of the measured table.",
    "NCPA.ref_terms": "Model of the differential NGS-path NCPA.",
    "NCPA.max_preset_rms_nm": "Largest preset offset RMS [nm].",
    "NCPA.command_matrix_tolerance_deg": "Use a stored Mc within this elevation [deg].",
    "NCPA.update": "Robust LUT update from Ref telemetry.",
    "NCPA.ref_gain": "Nodes and disturbances of the Ref gain table.",
    "NCPA.validation": "Condition and threshold of the gate's NCPA closed-loop check.",
    # ------------------------------------------------------------------ the system
    "SystemConfig.name": "Name of the configuration.",
    "SystemConfig.description": "Free text describing the configuration.",
    "SystemConfig.telescope": "Telescope pupil and fields.",
    "SystemConfig.site": "Observatory site.",
    "SystemConfig.atmosphere": "Turbulence profile and observing conditions.",
    "SystemConfig.reconstruction": "Reconstruction layers of the tomography.",
    "SystemConfig.lgs": "Sodium laser guide star asterism.",
    "SystemConfig.ngs": "Natural guide stars.",
    "SystemConfig.wfs": "Wavefront sensors.",
    "SystemConfig.dms": "Deformable mirrors.",
    "SystemConfig.projection": "Projection onto the DMs (seed Table 4).",
    "SystemConfig.loops": "HO, LO and Ref control loops.",
    "SystemConfig.compute": "Precision and execution options.",
    "SystemConfig.misregistration": "SPRINT mis-registration estimation.",
    "SystemConfig.validation": "Closed-loop validation gate.",
    "SystemConfig.schedule": "Elevation- and time-indexed matrix updates.",
    "SystemConfig.ncpa": "NCPA LUTs, presets and Ref gain table.",
    "SystemConfig.pupil": "WFS pupil-image registration estimation.",
    "SystemConfig.ngs_centroiding": "Windowed centre of gravity of the NGS slope computer.",
}


def config_models() -> dict[str, type[BaseModel]]:
    """Every configuration model of :mod:`morfeo_calib.config.models`, by class name."""
    from morfeo_calib.config import models

    return {
        name: cls
        for name, cls in inspect.getmembers(models, inspect.isclass)
        if issubclass(cls, BaseModel) and cls.__module__ == models.__name__ and cls.model_fields
    }


def description(model: str, field: str) -> str | None:
    """The description of ``model.field``, looked up through the model's bases (a
    :class:`~morfeo_calib.config.models.HOLoop` inherits its ``Loop`` fields' text)."""
    cls = config_models().get(model)
    for c in cls.__mro__ if cls is not None else ():
        text = FIELD_DOCS.get(f"{c.__name__}.{field}")
        if text:
            return text
    return FIELD_DOCS.get(f"{model}.{field}")


def missing_descriptions() -> list[str]:
    """``Model.field`` of every field without a description (empty when complete), and
    descriptions of fields that no longer exist."""
    out = []
    known = set()
    for name, cls in config_models().items():
        for f in cls.model_fields:
            known.add(f"{name}.{f}")
            if not description(name, f):
                out.append(f"{name}.{f}")
    out += [f"stale: {k}" for k in FIELD_DOCS if k not in known]
    return sorted(out)


def annotate_schema(schema: dict) -> dict:
    """Set the ``description`` of every property of a configuration's JSON Schema (its
    root and its ``$defs``) from :data:`FIELD_DOCS`, in place; returns the schema."""
    models = config_models()
    targets = [("SystemConfig", schema)] + list(schema.get("$defs", {}).items())
    for name, node in targets:
        if name not in models:
            continue
        for field_name, prop in node.get("properties", {}).items():
            text = description(name, field_name)
            if text:
                prop["description"] = text
    return schema


def _json(value) -> object:
    if isinstance(value, BaseModel):
        return value.model_dump(mode="json")
    if isinstance(value, tuple | list):
        return [_json(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _json(v) for k, v in value.items()}
    return value


def field_rows(model: BaseModel, prefix: str = "") -> list[dict]:
    """One row per leaf field of a configuration (nested models and sequences of models
    expanded, ``wfs[0].n_subap``): ``path``, the ``value`` in use, its ``default``
    (``None`` for a required field, ``"required": True``), whether the file ``set`` it,
    and its ``description`` — what ``config show --fields`` prints."""
    rows: list[dict] = []
    cls = type(model)
    for name, info in cls.model_fields.items():
        value = getattr(model, name)
        path = f"{prefix}{name}"
        if isinstance(value, BaseModel):
            rows += field_rows(value, path + ".")
            continue
        if isinstance(value, tuple) and value and all(isinstance(v, BaseModel) for v in value):
            for i, v in enumerate(value):
                rows += field_rows(v, f"{path}[{i}].")
            continue
        required = info.is_required()
        default = None if required else info.get_default(call_default_factory=True)
        rows.append(
            {
                "path": path,
                "value": _json(value),
                "default": None if required else _json(default),
                "required": required,
                "set": name in model.model_fields_set,
                "description": description(cls.__name__, name) or "",
            }
        )
    return rows
