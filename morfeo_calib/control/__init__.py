"""Temporal controllers and closed-loop transfer-function analysis."""
