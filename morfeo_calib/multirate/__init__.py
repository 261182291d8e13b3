"""Sensor-validity look-up tables and multirate fusion."""
