"""DriveCode for Hugging Face Transformers: numbers as a dedicated modality for driving LLMs.

Importing the package registers the DriveCode classes with transformers' Auto classes, and marks them
so that `save_pretrained` writes the remote-code files and an `auto_map` into every saved folder.
The public names are the remote-code set's (listed once, in `models/drivecode/__init__.py`) plus the wrappers.
"""

from .models import drivecode as _remote
from .models.drivecode import *  # noqa: F403 - the remote-code set's public names
from .wrapping import wrap_pretrained_lm
from .wrapping_vision import wrap_pretrained_vision_lm
from .wrapping_vlm import wrap_pretrained_vlm

__version__ = "0.1.0"

_remote.register_auto_classes()

__all__ = [*_remote.__all__, "wrap_pretrained_lm", "wrap_pretrained_vision_lm", "wrap_pretrained_vlm"]
