"""torch -> ONNX export of the M23D matcher, with m23d metadata and verification.

The metadata functions need onnx only; the export names (``export_checkpoint`` ...) load ``onnx_export`` and
with it torch on first use, so metadata-only work (``m23d export MODEL.onnx --set``, ``m23d quantize``,
``bench/calibrate_acceptance.py --write-model``) runs without torch.
"""

from importlib import import_module

from .metadata import build_metadata, copy_with_matching, read_metadata, set_metadata

_EXPORT_NAMES = (
    "DEFAULT_EXPORTER",
    "DEFAULT_TOLERANCE",
    "ExportReport",
    "VerifyCase",
    "VerifyRow",
    "default_verify_cases",
    "export_checkpoint",
    "export_matcher",
    "relative_error",
    "verify_onnx",
)


def __getattr__(name: str):
    if name in _EXPORT_NAMES:
        return getattr(import_module(".onnx_export", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["build_metadata", "copy_with_matching", "read_metadata", "set_metadata", *_EXPORT_NAMES]
