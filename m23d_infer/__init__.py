"""m23d_infer: the m23d runtime (numpy, ONNX Runtime, OpenCV, Open3D; never torch).

from m23d_infer import Registrar
reg = Registrar().register(image, cloud, K)   # reg.T_cam_from_cloud maps cloud -> camera
"""

from m23d_infer.config import MatcherConfig, get_config
from m23d_infer.errors import (
    ConfigError,
    DataError,
    InputFileError,
    InputShapeError,
    IntrinsicsError,
    M23DError,
    ModelFormatError,
)

__version__ = "0.1.0"

__all__ = [
    "Registrar",
    "Registration",
    "MatcherConfig",
    "get_config",
    "M23DError",
    "InputFileError",
    "InputShapeError",
    "IntrinsicsError",
    "ConfigError",
    "ModelFormatError",
    "DataError",
]


def __getattr__(name):  # lazy: importing the package stays cheap
    if name == "Registrar":
        from m23d_infer.registrar import Registrar

        return Registrar
    if name == "Registration":
        from m23d_infer.result import Registration

        return Registration
    raise AttributeError(f"module 'm23d_infer' has no attribute {name!r}")
