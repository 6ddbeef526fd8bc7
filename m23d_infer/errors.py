"""The library's exceptions. Every user mistake raises a subclass of M23DError
with a message that says what to fix."""


class M23DError(Exception):
    """Base class of every error m23d raises on purpose."""


class InputFileError(M23DError):
    """A file is missing, unreadable, truncated or of an unknown format."""


class InputShapeError(M23DError, ValueError):
    """An array has the wrong shape, dtype, size or contains NaN/Inf."""


class IntrinsicsError(InputShapeError):
    """K is not a valid 3x3 pinhole matrix."""


class ImageAspectError(InputShapeError):
    """The image's aspect ratio differs from the model input's (resizing would distort it)."""


class PriorPoseError(InputShapeError):
    """A pose prior (``T_init``) that is not a finite 4x4 rigid transform (rotation, translation, 0 0 0 1)."""


class ConfigError(M23DError, ValueError):
    """An unknown preset, an invalid config dict, or an incompatible checkpoint."""


class ModelFormatError(M23DError):
    """An ONNX file or checkpoint that is not an m23d model, or of an unknown format version."""


class DataError(M23DError):
    """A dataset directory or metadata file that is not in the expected layout."""


class TrainingError(M23DError):
    """Training cannot start or had to stop (e.g. a loss went NaN)."""


class ExportError(M23DError):
    """Exporting a checkpoint to ONNX failed, or the exported graph disagrees with PyTorch."""


class PretrainedWeightsError(M23DError):
    """Pretrained encoder weights are missing (their wheel is not installed) or do not fit the architecture."""
