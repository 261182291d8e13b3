"""Elevation-indexed update planning."""
