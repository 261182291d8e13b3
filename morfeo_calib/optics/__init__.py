"""Pupil, coordinate frames, sources and footprints (pure geometry, SI units)."""
