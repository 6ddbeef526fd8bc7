"""Mix prepared datasets into one (e.g. synthetic + real frames for training).

    m23d data mix OUT --source synth=datasets/synth-v1w --source real=datasets/real:4

Every source is a prepared folder (``SRC/metadata/<split>.pkl``, paths relative to ``SRC``). The mix
links each source as ``OUT/<name>`` (a symlink, nothing is copied) and writes ``OUT/metadata/<split>.pkl``
whose entries are the sources' entries with ``<name>/`` in front of their paths and scene names.
``:R`` repeats a source's *training* entries R times (real frames are few; repeating them weighs them
up in every epoch's random draw). Other splits are concatenated once, and each source's own copy is
also written as ``<split>_<name>`` (``val_real``), to be evaluated alone. ``OUT/metadata/mix.json`` records the recipe.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from m23d_infer.dataset import metadata_root, read_metadata, write_metadata
from m23d_infer.errors import DataError

PATH_KEYS = ("image_file", "depth_file", "cloud_file")


@dataclass(frozen=True)
class MixSource:
    name: str  # the folder name inside the mix
    folder: Path  # a prepared dataset (holding metadata/) or its metadata folder
    train_repeat: int = 1

    @classmethod
    def parse(cls, text: str) -> "MixSource":
        """``NAME=FOLDER[:REPEAT]`` -> MixSource (DataError on a malformed item)."""
        name, sep, rest = text.partition("=")
        folder, _, repeat = rest.rpartition(":") if rest.rpartition(":")[2].isdigit() else (rest, "", "1")
        if not sep or not name or "/" in name or not folder:
            raise DataError(f"--source takes NAME=FOLDER[:REPEAT], got {text!r}")
        if int(repeat) < 1:
            raise DataError(f"{text!r}: the repeat count must be >= 1")
        return cls(name, Path(folder), int(repeat))


def _prefixed(entry: dict, name: str) -> dict:
    out = dict(entry)
    out["scene_name"] = f"{name}/{entry['scene_name']}"
    for key in PATH_KEYS:
        out[key] = f"{name}/{entry[key]}"
    return out


def mix_datasets(out: str | os.PathLike, sources: list[MixSource]) -> dict[str, int]:
    """Write the mix (see the module docstring); returns {split: number of entries}.

    Raises:
        DataError: no sources, a repeated name, or a source without ``metadata/*.pkl``.
    """
    if not sources:
        raise DataError("a mix needs at least one --source")
    names = [s.name for s in sources]
    if len(set(names)) != len(names):
        raise DataError(f"source names must differ, got {names}")
    out = Path(out)
    (out / "metadata").mkdir(parents=True, exist_ok=True)
    splits: dict[str, list[dict]] = {}
    for src in sources:
        meta = src.folder / "metadata" if (src.folder / "metadata").is_dir() else src.folder
        pkls = sorted(meta.glob("*.pkl"))
        if not pkls:
            raise DataError(f"{meta} holds no split pickles; prepare the source first")
        link = out / src.name
        target = metadata_root(pkls[0])  # the folder the entries' paths are relative to
        if link.is_symlink() or link.exists():
            if not link.is_symlink() or link.resolve() != target:
                raise DataError(f"{link} exists and is not a link to {target}; pick another name or OUT")
        else:
            link.symlink_to(target, target_is_directory=True)
        for pkl in pkls:
            entries = [_prefixed(e, src.name) for e in read_metadata(pkl)]
            repeat = src.train_repeat if pkl.stem == "train" else 1
            splits.setdefault(pkl.stem, []).extend(entries * repeat)
            if pkl.stem != "train":  # each source's own split too, to report it alone
                splits[f"{pkl.stem}_{src.name}"] = entries
    for split, entries in splits.items():
        write_metadata(out / "metadata" / f"{split}.pkl", entries)
    counts = {split: len(entries) for split, entries in splits.items()}
    recipe = {
        "sources": [{"name": s.name, "folder": str(s.folder), "train_repeat": s.train_repeat} for s in sources],
        "entries": counts,
    }
    (out / "metadata" / "mix.json").write_text(json.dumps(recipe, indent=2))
    return counts
