# mini: the MORFEO topology scaled down so that every stage builds in seconds on 2 cores.
# 6 LGS WFS, 2 full-aperture LO + one 2x2 LO, 3 Ref, 3 DMs, 3 reconstruction layers,
# a 4-layer profile, on an 8 m pupil with the ELT's obstruction ratio and six spiders.
name: mini
description: MORFEO topology on an 8 m pupil, for tests, CI and make run.

telescope:
  diameter_m: 8.0
  obstruction_ratio: 0.283
  n_spiders: 6
  spider_width_m: 0.1
  pupil_samples: 80
  technical_fov_arcsec: 160.0
  science_fov_arcsec: 60.0

site:
  latitude_deg: -24.589
  longitude_deg: -70.192
  altitude_m: 3046.0

atmosphere:
  seeing_arcsec: 0.65
  outer_scale_m: 25.0
  zenith_angle_deg: 30.0
  heights_m:          [0,    2000, 8000, 16000]
  cn2_fractions:      [0.55, 0.2,  0.15, 0.1]
  wind_speed_m_s:     [6.0,  8.0,  20.0, 10.0]
  wind_direction_deg: [0,    90,   180,  270]

reconstruction:
  - {distance_m: 0,     n_modes: 60, first_mode: 5, pitch_m: 0.8}
  - {distance_m: 6000,  n_modes: 50, first_mode: 7, pitch_m: 1.6}
  - {distance_m: 16000, n_modes: 40, first_mode: 7, pitch_m: 2.4}

lgs:
  radius_arcsec: 45.0
  position_angles_deg: [30, 90, 150, 210, 270, 330]
  sodium_altitude_m: 90000.0
  sodium_thickness_m: 10000.0
  launch_radius_m: 5.0

ngs:
  - {name: NGS1, radius_arcsec: 46.2, position_angle_deg: 303.5, magnitudes: {H: 15.8, R: 16.8}}
  - {name: NGS2, radius_arcsec: 42.5, position_angle_deg: 78.9,  magnitudes: {H: 16.0, R: 17.9}}
  - {name: NGS3, radius_arcsec: 42.7, position_angle_deg: 197.0, magnitudes: {H: 16.5, R: 18.7}}

wfs:
  - {name: LGSWFS1, kind: lgs, source: LGS1, n_subap: 10, fov_arcsec: 16.1, pixels_per_subap: 14,
     pixel_scale_arcsec: 1.15, wavelength_nm: 589, band: Na, frame_rate_hz: 500,
     lenslet_rotation_deg: 6.2}
  - {name: LGSWFS2, kind: lgs, source: LGS2, n_subap: 10, fov_arcsec: 16.1, pixels_per_subap: 14,
     pixel_scale_arcsec: 1.15, wavelength_nm: 589, band: Na, frame_rate_hz: 500,
     lenslet_rotation_deg: 14.2}
  - {name: LGSWFS3, kind: lgs, source: LGS3, n_subap: 10, fov_arcsec: 16.1, pixels_per_subap: 14,
     pixel_scale_arcsec: 1.15, wavelength_nm: 589, band: Na, frame_rate_hz: 500,
     lenslet_rotation_deg: -6.2}
  - {name: LGSWFS4, kind: lgs, source: LGS4, n_subap: 10, fov_arcsec: 16.1, pixels_per_subap: 14,
     pixel_scale_arcsec: 1.15, wavelength_nm: 589, band: Na, frame_rate_hz: 500,
     lenslet_rotation_deg: 6.2}
  - {name: LGSWFS5, kind: lgs, source: LGS5, n_subap: 10, fov_arcsec: 16.1, pixels_per_subap: 14,
     pixel_scale_arcsec: 1.15, wavelength_nm: 589, band: Na, frame_rate_hz: 500,
     lenslet_rotation_deg: 14.2}
  - {name: LGSWFS6, kind: lgs, source: LGS6, n_subap: 10, fov_arcsec: 16.1, pixels_per_subap: 14,
     pixel_scale_arcsec: 1.15, wavelength_nm: 589, band: Na, frame_rate_hz: 500,
     lenslet_rotation_deg: -6.2}
  - {name: LOWFS1, kind: lo, source: NGS1, n_subap: 1, fov_arcsec: 1.8, pixels_per_subap: 258,
     pixel_scale_arcsec: 0.007, wavelength_nm: 1650, band: H, frame_rate_hz: 500}
  - {name: LOWFS2, kind: lo, source: NGS2, n_subap: 1, fov_arcsec: 1.8, pixels_per_subap: 258,
     pixel_scale_arcsec: 0.007, wavelength_nm: 1650, band: H, frame_rate_hz: 500}
  - {name: LOWFS3, kind: lo, source: NGS3, n_subap: 2, fov_arcsec: 1.8, pixels_per_subap: 120,
     pixel_scale_arcsec: 0.015, wavelength_nm: 1650, band: H, frame_rate_hz: 250}
  - {name: REFWFS1, kind: ref, source: NGS1, n_subap: 4, fov_arcsec: 4.6, pixels_per_subap: 28,
     pixel_scale_arcsec: 0.165, wavelength_nm: 750, band: R, frame_rate_hz: 100}
  - {name: REFWFS2, kind: ref, source: NGS2, n_subap: 4, fov_arcsec: 4.6, pixels_per_subap: 28,
     pixel_scale_arcsec: 0.165, wavelength_nm: 750, band: R, frame_rate_hz: 83.33333333333333}
  - {name: REFWFS3, kind: ref, source: NGS3, n_subap: 4, fov_arcsec: 4.6, pixels_per_subap: 28,
     pixel_scale_arcsec: 0.165, wavelength_nm: 750, band: R, frame_rate_hz: 41.666666666666664}

dms:
  - {name: M4,  conjugation_m: 600,   pitch_m: 0.8, n_modes: 70, first_mode: 2}
  - {name: DM2, conjugation_m: 6500,  pitch_m: 1.6, n_modes: 40, first_mode: 5}
  - {name: DM1, conjugation_m: 17500, pitch_m: 2.4, n_modes: 40, first_mode: 2}

projection:
  field: large_science_fov
  tikhonov_relative: 1.0e-3

compute:
  dtype: float64
  n_workers: 2

# LGS-path NCPA/flexure model (Zernike, nm RMS) and the Ref differential NCPA over the
# technical field: illustrative amplitudes of a few tens of nm (docs/ncpa.md).
ncpa:
  lgs_terms:
    - {noll: 5, constant_nm: 30.0, elevation_cos_nm: 20.0}
    - {noll: 6, elevation_sin_nm: -10.0, derotation_order: 2, derotation_cos_nm: 15.0}
    - {noll: 7, elevation_cos_nm: 12.0, derotation_order: 1, derotation_sin_nm: 8.0}
    - {noll: 11, constant_nm: 5.0, sodium_per_km_nm: 0.8}
  ref_terms:
    - {noll: 5, x_nm: 20.0}
    - {noll: 6, yy_nm: 15.0}
    - {noll: 8, xy_nm: 10.0}
