"""The configurations shipped with morfeo_calib (data only; see morfeo_calib.config.shipped)."""
