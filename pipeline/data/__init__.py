"""Demonstration datasets: the LeRobot v3 schema and a crash-safe writer, checks and repair."""

from pipeline.data.schema import (DEFAULT_TASK, FPS, GOAL_IMAGE_KEY, IMAGE_KEY, SCHEMA_VERSION, TRUTH_KEY, TRUTH_NAMES,
                                  action_names, default_state_names, goal_image_from_obs, legacy_schema_problem,
                                  schema_version, servo_features, truth_from_obs, wrist_image_from_obs)
from pipeline.data.lock import DatasetLock, DatasetLockedError
from pipeline.data.validate import (REPAIR_COMMAND, DatasetCheck, DatasetDamagedError, DatasetNotIntactError,
                                    check_dataset, repair_dataset, require_intact)
from pipeline.data.writer import DemoWriter, SchemaMismatchError, SettingsMismatchError, schema_differences

__all__ = ["DEFAULT_TASK", "FPS", "GOAL_IMAGE_KEY", "IMAGE_KEY", "REPAIR_COMMAND", "SCHEMA_VERSION", "TRUTH_KEY",
           "TRUTH_NAMES", "DatasetCheck", "DatasetDamagedError", "DatasetLock", "DatasetLockedError",
           "DatasetNotIntactError", "DemoWriter", "SchemaMismatchError", "SettingsMismatchError", "action_names",
           "check_dataset", "default_state_names", "goal_image_from_obs", "legacy_schema_problem", "repair_dataset",
           "require_intact", "schema_differences", "schema_version", "servo_features", "truth_from_obs",
           "wrist_image_from_obs"]
