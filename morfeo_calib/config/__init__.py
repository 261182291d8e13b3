"""System configuration: pydantic models, YAML loading, validators, derived geometry."""

from morfeo_calib.config.loader import config_sha256, load_config, parse_config
from morfeo_calib.config.models import SystemConfig

__all__ = ["SystemConfig", "config_sha256", "load_config", "parse_config"]
