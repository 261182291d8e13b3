# MORFEO baseline (seed paper and public MORFEO simulation parameters; see
# ../shared/REFERENCES.md in the project's planning notes and docs/configuration.md).
# Units are in the field names. Derived quantities (airmass, LGS range, footprints,
# valid subapertures, actuator counts) are computed: `morfeo-calib config show`.
name: morfeo
description: >-
  MORFEO on the ELT: 6 LGS WFS 68x68, 2 full-aperture LO + one 2x2 LO, 3 Ref 8x8,
  M4 + two post-focal DMs, 35-layer ESO median profile, 10 reconstruction layers.

telescope:
  diameter_m: 38.5
  obstruction_ratio: 0.283
  n_spiders: 6
  spider_width_m: 0.5
  spider_angle_deg: 0.0
  pupil_samples: 480
  technical_fov_arcsec: 160.0
  science_fov_arcsec: 60.0

site:
  latitude_deg: -24.589
  longitude_deg: -70.192
  altitude_m: 3046.0

atmosphere:
  seeing_arcsec: 0.65
  reference_wavelength_nm: 500.0
  outer_scale_m: 25.0
  zenith_angle_deg: 30.0
  heights_m: [30, 90, 150, 200, 245, 300, 390, 601, 1130, 1880, 2630, 3500, 4500, 5500,
              6500, 7500, 8500, 9500, 10500, 11500, 12500, 13500, 14500, 15500, 16500,
              17500, 18500, 19500, 20500, 21500, 22500, 23500, 24500, 25500, 26500]
  cn2_fractions: [0.241954, 0.119977, 0.0968817, 0.0589889, 0.0472911, 0.0472911,
                  0.0472911, 0.0472911, 0.0398925, 0.0323939, 0.0161969, 0.0260951,
                  0.0155971, 0.0103980, 0.00999811, 0.0119977, 0.00400924, 0.0139974,
                  0.0129975, 0.00700868, 0.0159970, 0.0258951, 0.0190964, 0.00986813,
                  0.00616883, 0.00400924, 0.00246953, 0.00215959, 0.00184965,
                  0.00135974, 0.00110979, 0.000616883, 0.000925825, 0.000493907,
                  0.000431918]
  wind_speed_m_s: [5.5, 5.5, 5.1, 5.5, 5.6, 5.7, 5.8, 6.0, 6.5, 7.0, 7.5, 8.5, 9.5, 11.5,
                   17.5, 23.0, 26.0, 29.0, 32.0, 27.0, 22.0, 14.5, 9.5, 6.3, 5.5, 6.0,
                   6.5, 7.0, 7.5, 8.0, 8.5, 9.0, 9.5, 10.0, 10.0]
  wind_direction_deg: [0, -180, 0, 0, 90, 180, 0, 0, 0, -180, 0, 0, -90, 0, 90, -180, 90,
                       0, -90, -90, 0, -90, 0, 0, 180, 180, 0, -180, 90, 0, 0, 180, -90,
                       90, -90]

# Ten layers at fixed distances along the line of sight, 5000 -> 2000 modes (~35k).
# Ground layer from astigmatism (mode 5), the others from the third radial order (7).
reconstruction:
  - {distance_m: 0,     n_modes: 5000, first_mode: 5, pitch_m: 0.44}
  - {distance_m: 1500,  n_modes: 4600, first_mode: 7, pitch_m: 0.48}
  - {distance_m: 3000,  n_modes: 4200, first_mode: 7, pitch_m: 0.52}
  - {distance_m: 5000,  n_modes: 3800, first_mode: 7, pitch_m: 0.58}
  - {distance_m: 7000,  n_modes: 3500, first_mode: 7, pitch_m: 0.63}
  - {distance_m: 9000,  n_modes: 3200, first_mode: 7, pitch_m: 0.68}
  - {distance_m: 11500, n_modes: 2900, first_mode: 7, pitch_m: 0.75}
  - {distance_m: 14000, n_modes: 2600, first_mode: 7, pitch_m: 0.83}
  - {distance_m: 17000, n_modes: 2300, first_mode: 7, pitch_m: 0.92}
  - {distance_m: 20000, n_modes: 2000, first_mode: 7, pitch_m: 1.04}

lgs:
  radius_arcsec: 45.0
  position_angles_deg: [30, 90, 150, 210, 270, 330]
  sodium_altitude_m: 90000.0
  sodium_thickness_m: 10000.0
  wavelength_nm: 589.0
  launch_radius_m: 22.0
  photons_per_m2_per_s: 5.0e6

# The three NGS feed both the LO and the Ref arms (common optical path).
ngs:
  - {name: NGS1, radius_arcsec: 46.2, position_angle_deg: 303.5, magnitudes: {H: 15.8, R: 16.8}}
  - {name: NGS2, radius_arcsec: 42.5, position_angle_deg: 78.9,  magnitudes: {H: 16.0, R: 17.9}}
  - {name: NGS3, radius_arcsec: 42.7, position_angle_deg: 197.0, magnitudes: {H: 16.5, R: 18.7}}

wfs:
  - {name: LGSWFS1, kind: lgs, source: LGS1, n_subap: 68, fov_arcsec: 16.1, pixels_per_subap: 14,
     pixel_scale_arcsec: 1.15, wavelength_nm: 589, band: Na, frame_rate_hz: 500,
     lenslet_rotation_deg: 6.2, read_noise_e: 3.0}
  - {name: LGSWFS2, kind: lgs, source: LGS2, n_subap: 68, fov_arcsec: 16.1, pixels_per_subap: 14,
     pixel_scale_arcsec: 1.15, wavelength_nm: 589, band: Na, frame_rate_hz: 500,
     lenslet_rotation_deg: 14.2, read_noise_e: 3.0}
  - {name: LGSWFS3, kind: lgs, source: LGS3, n_subap: 68, fov_arcsec: 16.1, pixels_per_subap: 14,
     pixel_scale_arcsec: 1.15, wavelength_nm: 589, band: Na, frame_rate_hz: 500,
     lenslet_rotation_deg: -6.2, read_noise_e: 3.0}
  - {name: LGSWFS4, kind: lgs, source: LGS4, n_subap: 68, fov_arcsec: 16.1, pixels_per_subap: 14,
     pixel_scale_arcsec: 1.15, wavelength_nm: 589, band: Na, frame_rate_hz: 500,
     lenslet_rotation_deg: 6.2, read_noise_e: 3.0}
  - {name: LGSWFS5, kind: lgs, source: LGS5, n_subap: 68, fov_arcsec: 16.1, pixels_per_subap: 14,
     pixel_scale_arcsec: 1.15, wavelength_nm: 589, band: Na, frame_rate_hz: 500,
     lenslet_rotation_deg: 14.2, read_noise_e: 3.0}
  - {name: LGSWFS6, kind: lgs, source: LGS6, n_subap: 68, fov_arcsec: 16.1, pixels_per_subap: 14,
     pixel_scale_arcsec: 1.15, wavelength_nm: 589, band: Na, frame_rate_hz: 500,
     lenslet_rotation_deg: -6.2, read_noise_e: 3.0}
  # LO: two full-aperture tip-tilt sensors and one 2x2 (tip-tilt and focus), H band.
  # Integration times from seed Table 2 for the NGS H magnitudes above.
  - {name: LOWFS1, kind: lo, source: NGS1, n_subap: 1, fov_arcsec: 1.8, pixels_per_subap: 258,
     pixel_scale_arcsec: 0.007, wavelength_nm: 1650, band: H, frame_rate_hz: 500}
  - {name: LOWFS2, kind: lo, source: NGS2, n_subap: 1, fov_arcsec: 1.8, pixels_per_subap: 258,
     pixel_scale_arcsec: 0.007, wavelength_nm: 1650, band: H, frame_rate_hz: 500}
  - {name: LOWFS3, kind: lo, source: NGS3, n_subap: 2, fov_arcsec: 1.8, pixels_per_subap: 120,
     pixel_scale_arcsec: 0.015, wavelength_nm: 1650, band: H, frame_rate_hz: 250}
  # Ref (truth sensing): three 8x8, R band; integration times from seed Table 3.
  - {name: REFWFS1, kind: ref, source: NGS1, n_subap: 8, fov_arcsec: 4.6, pixels_per_subap: 28,
     pixel_scale_arcsec: 0.165, wavelength_nm: 750, band: R, frame_rate_hz: 100}
  - {name: REFWFS2, kind: ref, source: NGS2, n_subap: 8, fov_arcsec: 4.6, pixels_per_subap: 28,
     pixel_scale_arcsec: 0.165, wavelength_nm: 750, band: R, frame_rate_hz: 83.33333333333333}
  - {name: REFWFS3, kind: ref, source: NGS3, n_subap: 8, fov_arcsec: 4.6, pixels_per_subap: 28,
     pixel_scale_arcsec: 0.165, wavelength_nm: 750, band: R, frame_rate_hz: 41.666666666666664}

dms:
  - {name: M4,  conjugation_m: 600,   pitch_m: 0.50, n_modes: 4519, first_mode: 2,
     influence: {kind: gaussian, coupling: 0.3}}
  - {name: DM2, conjugation_m: 6500,  pitch_m: 1.16, n_modes: 720,  first_mode: 5,
     influence: {kind: gaussian, coupling: 0.3}}
  - {name: DM1, conjugation_m: 17500, pitch_m: 1.44, n_modes: 1026, first_mode: 2,
     influence: {kind: gaussian, coupling: 0.3}}

projection:
  field: large_science_fov      # seed Table 4; or small_science_fov, or custom + rings
  tikhonov_relative: 1.0e-3

loops:
  ho:  {rate_hz: 500, delay_frames: 3, law: polc,
        controller: {kind: integrator, gain: 0.25}}
  lo:  {rate_hz: 500, delay_frames: 2,
        controller: {kind: iir, gain: 0.4, zeros: [0.85, 0.45], poles: [1.0, 0.995]},
        focus_controller: {kind: integrator, gain: 0.3}}
  ref: {rate_hz: 100, delay_frames: 2,
        controller: {kind: integrator, gain: 6.0e-4}}

compute:
  dtype: float32
  n_workers: 2
  threads_per_worker: 1

# The gate at full scale (`morfeo-calib validate`): the runner at half the linear
# sampling of mini's default fits this 24 GB machine (about 12 GiB; oversampling 2 needs
# about 50 GB). The paired reference (the runner's own MMSE and its model ratio) needs the
# dense LGS slope covariance over every runner layer node (38 640 slopes × ~1.4 M nodes):
# it is mini's check, off here; so is the Ref step response (four more runs of 335 frames,
# about 45 min at 2 s per full-scale frame). No product reads these fields: the keys do
# not change.
validation:
  oversampling: 1
  paired_reference: false
  ref_step_check: false
