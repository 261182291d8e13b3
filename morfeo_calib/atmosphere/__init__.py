"""Cn² profiles, layer compression, von Kármán covariances and phase screens."""
