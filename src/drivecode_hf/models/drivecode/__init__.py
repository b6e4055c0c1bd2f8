"""The DriveCode remote-code set: every file here is copied, flat, into saved checkpoint folders.

Rule (enforced by `tests/test_layout.py`): these files import only the standard library, numpy, torch,
transformers (pillow inside `try:`) and each other as `from .sibling import X`; nothing else lives here.
This `__init__` is not copied into checkpoints: it lists the public names once (`drivecode_hf` re-exports them)
and registers the classes with transformers' Auto classes (`register_auto_classes`, run by `import drivecode_hf`).
"""

from transformers import (
    AutoConfig,
    AutoImageProcessor,
    AutoModel,
    AutoModelForCausalLM,
    AutoModelForImageTextToText,
    AutoProcessor,
)

from .collator_drivecode import DriveCodeDataCollator
from .configuration_drivecode import NUMBER_MODES, DriveCodeConfig
from .configuration_vlm_drivecode import DriveCodeVLMConfig
from .generation_drivecode import DriveCodeGenerateOutput, DriveCodeTextStreamer
from .image_processing_drivecode import DriveCodeImageProcessor, image_processor_available
from .modeling_drivecode import (
    DriveCodeCausalLMOutputWithPast,
    DriveCodeForCausalLM,
    DriveCodeNumberHead,
    DriveCodeNumberProjector,
    DriveCodePreTrainedModel,
)
from .modeling_vlm_drivecode import DriveCodeVLMForConditionalGeneration
from .number_text_drivecode import NumberSpan, NumberTextConfig, extract_numbers
from .pipeline_drivecode import DriveCodePipeline, register_pipeline, save_drivecode_folder
from .processing_drivecode import DriveCodeProcessor, register_processor
from .processing_vlm_drivecode import DriveCodeVLMProcessor, register_vlm_processor
from .vision_drivecode import DriveCodeMultiModalProjector, DriveCodeVisionModule


def register_auto_classes() -> None:
    """Registers the DriveCode classes with the Auto classes, and marks them so that `save_pretrained` writes the
    remote-code files and an `auto_map` into every saved folder."""
    AutoConfig.register(DriveCodeConfig.model_type, DriveCodeConfig, exist_ok=True)
    AutoModel.register(DriveCodeConfig, DriveCodeForCausalLM, exist_ok=True)
    AutoModelForCausalLM.register(DriveCodeConfig, DriveCodeForCausalLM, exist_ok=True)
    AutoModelForImageTextToText.register(DriveCodeConfig, DriveCodeForCausalLM, exist_ok=True)
    if image_processor_available():  # needs pillow (the `vision` extra)
        AutoImageProcessor.register(
            DriveCodeConfig, slow_image_processor_class=DriveCodeImageProcessor, exist_ok=True
        )
        DriveCodeImageProcessor.register_for_auto_class("AutoImageProcessor")
    DriveCodeConfig.register_for_auto_class("AutoConfig")
    DriveCodeForCausalLM.register_for_auto_class("AutoModelForCausalLM")
    register_processor()
    register_pipeline()
    # The pretrained-VLM wrapper (`wrap_pretrained_vlm`).
    AutoConfig.register(DriveCodeVLMConfig.model_type, DriveCodeVLMConfig, exist_ok=True)
    for auto_class in (AutoModel, AutoModelForCausalLM, AutoModelForImageTextToText):
        auto_class.register(DriveCodeVLMConfig, DriveCodeVLMForConditionalGeneration, exist_ok=True)
    AutoProcessor.register(DriveCodeVLMConfig, DriveCodeVLMProcessor, exist_ok=True)
    DriveCodeVLMConfig.register_for_auto_class("AutoConfig")
    DriveCodeVLMForConditionalGeneration.register_for_auto_class("AutoModelForCausalLM")
    register_vlm_processor()


__all__ = [
    "NUMBER_MODES",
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
    "DriveCodeVLMConfig",
    "DriveCodeVLMForConditionalGeneration",
    "DriveCodeVLMProcessor",
    "DriveCodeVisionModule",
    "NumberSpan",
    "NumberTextConfig",
    "extract_numbers",
    "image_processor_available",
    "register_auto_classes",
    "register_pipeline",
    "register_processor",
    "register_vlm_processor",
    "save_drivecode_folder",
]
