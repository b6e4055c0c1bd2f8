"""DriveCode for Hugging Face Transformers: numbers as a dedicated modality for driving LLMs.

Importing the package registers the DriveCode classes with transformers' Auto classes, and marks them
so that `save_pretrained` writes the remote-code files and an `auto_map` into every saved folder.
"""

from transformers import (
    AutoConfig,
    AutoImageProcessor,
    AutoModel,
    AutoModelForCausalLM,
    AutoModelForImageTextToText,
)

from .models.drivecode.configuration_drivecode import NUMBER_MODES, DriveCodeConfig
from .models.drivecode.configuration_vlm_drivecode import DriveCodeVLMConfig
from .models.drivecode.generation_drivecode import DriveCodeGenerateOutput, DriveCodeTextStreamer
from .models.drivecode.image_processing_drivecode import DriveCodeImageProcessor, image_processor_available
from .models.drivecode.modeling_drivecode import (
    DriveCodeCausalLMOutputWithPast,
    DriveCodeForCausalLM,
    DriveCodeNumberHead,
    DriveCodeNumberProjector,
    DriveCodePreTrainedModel,
)
from .models.drivecode.modeling_vlm_drivecode import DriveCodeVLMForConditionalGeneration
from .models.drivecode.number_text_drivecode import NumberSpan, NumberTextConfig, extract_numbers
from .models.drivecode.pipeline_drivecode import DriveCodePipeline, register_pipeline, save_drivecode_folder
from .models.drivecode.processing_drivecode import DriveCodeProcessor, register_processor
from .models.drivecode.processing_vlm_drivecode import DriveCodeVLMProcessor, register_vlm_processor
from .models.drivecode.vision_drivecode import DriveCodeMultiModalProjector, DriveCodeVisionModule
from .wrapping import wrap_pretrained_lm
from .wrapping_vision import wrap_pretrained_vision_lm
from .wrapping_vlm import wrap_pretrained_vlm

__version__ = "0.1.0"


def _register() -> None:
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
    _register_vlm()


def _register_vlm() -> None:
    from transformers import AutoProcessor

    AutoConfig.register(DriveCodeVLMConfig.model_type, DriveCodeVLMConfig, exist_ok=True)
    for auto_class in (AutoModel, AutoModelForCausalLM, AutoModelForImageTextToText):
        auto_class.register(DriveCodeVLMConfig, DriveCodeVLMForConditionalGeneration, exist_ok=True)
    AutoProcessor.register(DriveCodeVLMConfig, DriveCodeVLMProcessor, exist_ok=True)
    DriveCodeVLMConfig.register_for_auto_class("AutoConfig")
    DriveCodeVLMForConditionalGeneration.register_for_auto_class("AutoModelForCausalLM")
    register_vlm_processor()


_register()

__all__ = [
    "NUMBER_MODES",
    "DriveCodeCausalLMOutputWithPast",
    "DriveCodeConfig",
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
    "save_drivecode_folder",
    "wrap_pretrained_lm",
    "wrap_pretrained_vision_lm",
    "wrap_pretrained_vlm",
]
