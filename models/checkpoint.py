"""Matcher checkpoints: one ``torch.save`` dict, validated on load (docs/CONTRACTS.md).

Layout::

    {"format": "m23d-checkpoint", "format_version": FORMAT_VERSION,
     "config": cfg.to_dict(), "model": matcher.state_dict(),
     "neighbor_limits": [K_0, ..., K_S-1], "provenance": {...},
     "train_state": {...}}          # optional: optimizer, step, epoch, rng, aux_model (MAE/RL) ...

Training-only parameters live only under ``train_state["aux_model"]``; the
matcher's state_dict holds the inference network only (kernel points included).
"""

from __future__ import annotations

import os
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import torch

from m23d_infer.config import FORMAT_VERSION, MatcherConfig
from m23d_infer.errors import ConfigError, InputFileError, ModelFormatError

from .matcher import Matcher, build_matcher

#: Value of the checkpoint dict's "format" key.
CHECKPOINT_FORMAT = "m23d-checkpoint"


@dataclass
class Checkpoint:
    """A loaded checkpoint. ``matcher`` is built from ``config``, weights loaded, in eval mode."""

    config: MatcherConfig
    matcher: Matcher
    neighbor_limits: tuple[int, ...]
    provenance: dict[str, Any] = field(default_factory=dict)
    train_state: dict[str, Any] | None = None


def _check_limits(limits: Sequence[int], cfg: MatcherConfig, where: str) -> tuple[int, ...]:
    try:
        out = tuple(int(k) for k in limits)
    except (TypeError, ValueError):
        raise ModelFormatError(f"{where}: neighbor_limits must be a list of ints, got {limits!r}") from None
    if len(out) != cfg.points.num_stages or min(out, default=0) < 1:
        raise ModelFormatError(
            f"{where}: neighbor_limits {out} must be {cfg.points.num_stages} positive ints (one per point stage)"
        )
    return out


def save_checkpoint(
    path: str | os.PathLike,
    matcher: Matcher,
    neighbor_limits: Sequence[int],
    provenance: dict[str, Any] | None = None,
    train_state: dict[str, Any] | None = None,
) -> Path:
    """Write ``matcher`` (its config and state_dict), the neighbour limits and provenance.

    Args:
        path: output file (parent folders are created). Written atomically (tmp + rename).
        matcher: the network; its ``cfg`` is stored as ``config``.
        neighbor_limits: (K_0..K_S-1) calibrated on the training data.
        provenance: JSON-able description (training data, commit, epochs, ...).
        train_state: optional training state (optimizer, step, aux_model, ...).
    Returns:
        The path written.
    """
    cfg = matcher.cfg
    data = {
        "format": CHECKPOINT_FORMAT,
        "format_version": FORMAT_VERSION,
        "config": cfg.to_dict(),
        "model": {k: v.detach().cpu() for k, v in matcher.state_dict().items()},
        "neighbor_limits": list(_check_limits(neighbor_limits, cfg, "save_checkpoint")),
        "provenance": dict(provenance or {}),
    }
    if train_state is not None:
        data["train_state"] = train_state
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(data, tmp)
    os.replace(tmp, path)
    return path


def _unpickling_reason(exc: Exception) -> str:
    """The one line of torch's (multi-paragraph) unpickling message that names what failed."""
    text = str(exc)
    _, marker, detail = text.partition("WeightsUnpickler error:")
    detail = (detail if marker else text).split("Check the documentation")[0]
    return " ".join(detail.split()) or type(exc).__name__


def load_checkpoint(path: str | os.PathLike, *, weights_only: bool = True) -> Checkpoint:
    """Read and validate a checkpoint written by :func:`save_checkpoint`.

    Args:
        path: the ``.pt`` file.
        weights_only: torch.load's safe mode (tensors and plain Python values only).
            Pass False only for a file you trust whose train_state holds other objects.
    Raises:
        InputFileError: the file does not exist.
        ModelFormatError: not a torch file, not a dict, not an m23d checkpoint, unknown format version,
            bad neighbour limits.
        ConfigError: the stored config is invalid, or the weights do not fit the network it describes.
    """
    path = Path(path)
    if not path.is_file():
        raise InputFileError(f"checkpoint {path} does not exist")
    try:
        data = torch.load(path, map_location="cpu", weights_only=weights_only)
    except pickle.UnpicklingError as exc:
        reason = _unpickling_reason(exc)
        foreign = weights_only and "global" in reason.lower()  # a pickled object the safe loader refuses
        hint = " (it holds objects other than tensors/plain values; load it with weights_only=False if you trust it)"
        raise ModelFormatError(f"{path} could not be read as a checkpoint{hint if foreign else ''}: {reason}") from None
    except Exception as exc:  # torch raises RuntimeError/EOFError/... for non-torch or truncated files
        raise ModelFormatError(f"{path} is not a readable torch checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(data, dict):
        raise ModelFormatError(f"{path} holds a {type(data).__name__}, not an m23d checkpoint dict")
    if data.get("format") != CHECKPOINT_FORMAT:
        raise ModelFormatError(
            f"{path} is not an m23d checkpoint (format {data.get('format')!r}, expected {CHECKPOINT_FORMAT!r})"
        )
    version = data.get("format_version")
    if version != FORMAT_VERSION:
        raise ModelFormatError(
            f"{path} has checkpoint format version {version!r}; this m23d reads version {FORMAT_VERSION}"
        )
    for key in ("config", "model", "neighbor_limits"):
        if key not in data:
            raise ModelFormatError(f"{path}: checkpoint key {key!r} is missing")
    try:
        cfg = MatcherConfig.from_dict(data["config"])
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    limits = _check_limits(data["neighbor_limits"], cfg, str(path))
    state = data["model"]
    if not isinstance(state, dict):
        raise ModelFormatError(f"{path}: 'model' is a {type(state).__name__}, not a state_dict")
    try:
        matcher = build_matcher(cfg)
    except (ValueError, TypeError, RuntimeError) as exc:  # a hand-edited or foreign config that passed from_dict
        raise ConfigError(f"{path}: the config does not describe a matcher that can be built ({exc})") from None
    _load_state(matcher, state, path)
    matcher.eval()
    provenance = data.get("provenance") or {}
    return Checkpoint(cfg, matcher, limits, dict(provenance), data.get("train_state"))


def update_provenance(path: str | os.PathLike, changes: dict[str, Any]) -> Path:
    """Set keys of a checkpoint's provenance in place (e.g. its calibrated ``acceptance_rule``).

    Everything else (config, weights, neighbour limits, train_state) is kept as it is. The file is
    validated by :func:`load_checkpoint` first and replaced atomically (tmp + rename), so a failure
    leaves the original untouched. Raises what :func:`load_checkpoint` raises.
    """
    path = Path(path)
    load_checkpoint(path)  # typed errors for a missing, foreign or broken file, before anything is written
    data = torch.load(path, map_location="cpu", weights_only=True)
    data["provenance"] = {**(data.get("provenance") or {}), **changes}
    tmp = path.with_name(path.name + ".tmp")
    torch.save(data, tmp)
    os.replace(tmp, path)
    return path


def _load_state(matcher: Matcher, state: dict, path: Path) -> None:
    expected = matcher.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong = sorted(
        f"{k} {tuple(state[k].shape)} != {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state and hasattr(state[k], "shape") and tuple(state[k].shape) != tuple(v.shape)
    )
    if missing or unexpected or wrong:
        parts = []
        for label, items in (("missing", missing), ("unexpected", unexpected), ("wrong shape", wrong)):
            if items:
                parts.append(f"{len(items)} {label} (e.g. {', '.join(items[:3])})")
        raise ConfigError(
            f"{path}: the weights do not match the network of its config {matcher.cfg.name!r}: " + "; ".join(parts)
        )
    try:
        matcher.load_state_dict(state, strict=True)
    except (RuntimeError, TypeError, AttributeError) as exc:
        raise ConfigError(f"{path}: the weights could not be loaded into the matcher: {exc}") from None
