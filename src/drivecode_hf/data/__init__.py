"""Driving data: the highway-env generator, its dataset folders, and loaders for LLaVA / DriveGPT4 / OmniDrive.

`load_driving_dataset` (a `datasets.DatasetDict`) is named so that it does not shadow `datasets.load_dataset`.

`highway_env` is imported lazily, so this package imports without the `sim` extra.
"""

from .dataset_io import load_driving_dataset
from .highway import (
    QUESTION,
    SCENARIOS,
    DrivingStateTracker,
    controls_to_action,
    describe_behaviour,
    generate_dataset,
    install_rule_based_ego,
    make_env,
)
from .loaders import (
    load_drivegpt4_bddx,
    load_llava_json,
    load_omnidrive_path_data,
    validate_rows,
)

__all__ = [
    "QUESTION",
    "SCENARIOS",
    "DrivingStateTracker",
    "controls_to_action",
    "describe_behaviour",
    "generate_dataset",
    "install_rule_based_ego",
    "load_drivegpt4_bddx",
    "load_driving_dataset",
    "load_llava_json",
    "load_omnidrive_path_data",
    "make_env",
    "validate_rows",
]
