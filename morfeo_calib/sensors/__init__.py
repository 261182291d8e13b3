"""Shack-Hartmann geometry, valid subapertures, slope model and noise."""
