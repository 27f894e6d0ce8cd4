"""Demonstration datasets: the LeRobot v3 schema and a crash-safe writer, checks and repair."""

from pipeline.data.schema import (DEFAULT_TASK, ENVIRONMENT_STATE_NAMES, FPS, IMAGE_KEY, action_names,
                                  default_state_names, environment_state_from_obs, servo_features,
                                  wrist_image_from_obs)
from pipeline.data.lock import DatasetLock, DatasetLockedError
from pipeline.data.validate import (REPAIR_COMMAND, DatasetCheck, DatasetDamagedError, DatasetNotIntactError,
                                    check_dataset, repair_dataset, require_intact)
from pipeline.data.writer import DemoWriter, SchemaMismatchError, SettingsMismatchError, schema_differences

__all__ = ["DEFAULT_TASK", "ENVIRONMENT_STATE_NAMES", "FPS", "IMAGE_KEY", "REPAIR_COMMAND", "DatasetCheck",
           "DatasetDamagedError", "DatasetLock", "DatasetLockedError", "DatasetNotIntactError", "DemoWriter",
           "SchemaMismatchError", "SettingsMismatchError", "action_names", "check_dataset", "default_state_names",
           "environment_state_from_obs", "repair_dataset", "require_intact", "schema_differences", "servo_features",
           "wrist_image_from_obs"]
