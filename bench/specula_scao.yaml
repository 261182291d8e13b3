name: scao8m
description: 8 m SCAO for the SPECULA closed-loop check
telescope: {diameter_m: 8.0, obstruction_ratio: 0.14, n_spiders: 0, spider_width_m: 0.0, pupil_samples: 80, technical_fov_arcsec: 160.0, science_fov_arcsec: 60.0}
atmosphere: {seeing_arcsec: 0.7, outer_scale_m: 25.0, zenith_angle_deg: 0.0, heights_m: [0.0], cn2_fractions: [1.0], wind_speed_m_s: [10.0], wind_direction_deg: [0.0]}
reconstruction:
  - {distance_m: 0, n_modes: 60, first_mode: 2, pitch_m: 0.8}
ngs:
  - {name: NGS1, radius_arcsec: 0.0, position_angle_deg: 0.0, magnitudes: {H: 8.0}}
wfs:
  - {name: WFS1, kind: ref, source: NGS1, n_subap: 10, fov_arcsec: 4.0, pixels_per_subap: 16, pixel_scale_arcsec: 0.25, wavelength_nm: 1650, band: H, frame_rate_hz: 500}
dms:
  - {name: DM, conjugation_m: 0, pitch_m: 0.8, n_modes: 60, first_mode: 2}
