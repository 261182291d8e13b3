"""Influence functions, actuator grids and modal bases (KL, Zernike, low-order sets)."""
