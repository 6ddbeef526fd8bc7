"""torch -> ONNX export of the M23D matcher, with m23d metadata and verification."""
from .metadata import build_metadata, copy_with_matching, read_metadata, set_metadata
from .onnx_export import (
    DEFAULT_EXPORTER,
    DEFAULT_TOLERANCE,
    ExportReport,
    VerifyCase,
    VerifyRow,
    default_verify_cases,
    export_checkpoint,
    export_matcher,
    relative_error,
    verify_onnx,
)

__all__ = [
    "DEFAULT_EXPORTER",
    "DEFAULT_TOLERANCE",
    "ExportReport",
    "VerifyCase",
    "VerifyRow",
    "build_metadata",
    "copy_with_matching",
    "default_verify_cases",
    "export_checkpoint",
    "export_matcher",
    "read_metadata",
    "relative_error",
    "set_metadata",
    "verify_onnx",
]
