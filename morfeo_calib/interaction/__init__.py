"""Synthetic interaction matrices (stage interaction)."""
