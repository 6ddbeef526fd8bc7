"""The PyTorch M23D matcher (inference network), its checkpoints and its cost."""

from .checkpoint import CHECKPOINT_FORMAT, Checkpoint, load_checkpoint, save_checkpoint
from .complexity import Complexity, count_parameters, model_complexity
from .matcher import Encoded, Matcher, build_matcher

__all__ = [
    "CHECKPOINT_FORMAT",
    "Checkpoint",
    "Complexity",
    "Encoded",
    "Matcher",
    "build_matcher",
    "count_parameters",
    "load_checkpoint",
    "model_complexity",
    "save_checkpoint",
]
