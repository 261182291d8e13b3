"""Projection onto the DMs, virtual-to-physical DM matrix and command matrix."""
