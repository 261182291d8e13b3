"""SPRINT-style mis-registration estimation (stage misregistration)."""
