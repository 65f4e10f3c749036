"""Config of one tower: pydantic models (`models`) and the one loader (`loader`)."""

from towerwatch.config.loader import ConfigError, apply_env_overrides, config_from_dict, load_config
from towerwatch.config.models import (
    DEFAULT_CLEARANCES_BY_KV,
    OBJECT_CLASSES,
    ApiConfig,
    CameraConfig,
    CamerasConfig,
    ClassThresholds,
    ClearanceLimits,
    ConductorConfig,
    ScheduleConfig,
    StorageConfig,
    ThresholdsConfig,
    TowerConfig,
    ViewConfig,
    default_threshold_tree,
    voltage_class_for,
)

__all__ = [
    "DEFAULT_CLEARANCES_BY_KV",
    "OBJECT_CLASSES",
    "ApiConfig",
    "CameraConfig",
    "CamerasConfig",
    "ClassThresholds",
    "ClearanceLimits",
    "ConductorConfig",
    "ConfigError",
    "ScheduleConfig",
    "StorageConfig",
    "ThresholdsConfig",
    "TowerConfig",
    "ViewConfig",
    "apply_env_overrides",
    "config_from_dict",
    "default_threshold_tree",
    "load_config",
    "voltage_class_for",
]
