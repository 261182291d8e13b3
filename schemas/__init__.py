"""The JSON Schemas generated from the models (data only; `morfeo-calib config schema`)."""
