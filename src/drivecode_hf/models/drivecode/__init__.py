"""The DriveCode remote-code set: every file here is copied, flat, into saved checkpoint folders.

Rule (enforced by `tests/test_layout.py`): these files import only the standard library, numpy, torch,
transformers (pillow inside `try:`) and each other as `from .sibling import X`; nothing else lives here.
This `__init__` is not copied into checkpoints and only re-exports the public names.
"""

from .collator_drivecode import DriveCodeDataCollator
from .configuration_drivecode import NUMBER_MODES, DriveCodeConfig
from .generation_drivecode import DriveCodeGenerateOutput, DriveCodeTextStreamer
from .image_processing_drivecode import DriveCodeImageProcessor, image_processor_available
from .modeling_drivecode import (
    DriveCodeCausalLMOutputWithPast,
    DriveCodeForCausalLM,
    DriveCodeNumberHead,
    DriveCodeNumberProjector,
    DriveCodePreTrainedModel,
)
from .number_text_drivecode import NumberSpan, NumberTextConfig, extract_numbers
from .pipeline_drivecode import DriveCodePipeline, register_pipeline, save_drivecode_folder
from .processing_drivecode import DriveCodeProcessor, register_processor
from .vision_drivecode import DriveCodeMultiModalProjector, DriveCodeVisionModule

__all__ = [
    "DriveCodeCausalLMOutputWithPast",
    "DriveCodeConfig",
    "DriveCodeDataCollator",
    "DriveCodeForCausalLM",
    "DriveCodeGenerateOutput",
    "DriveCodeImageProcessor",
    "DriveCodeMultiModalProjector",
    "DriveCodeNumberHead",
    "DriveCodeNumberProjector",
    "DriveCodePipeline",
    "DriveCodePreTrainedModel",
    "DriveCodeProcessor",
    "DriveCodeTextStreamer",
    "DriveCodeVisionModule",
    "NUMBER_MODES",
    "NumberSpan",
    "NumberTextConfig",
    "extract_numbers",
    "image_processor_available",
    "register_pipeline",
    "register_processor",
    "save_drivecode_folder",
]
