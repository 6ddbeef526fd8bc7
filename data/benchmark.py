"""The project's fixed-seed synthetic benchmark, ``synth-v1``.

One command rebuilds it from nothing but the repository::

    m23d data synth-v1 data/synth-v1          # or: python -m m23d.data.benchmark data/synth-v1
    m23d data synth-v1 data/synth-v1w --recipe synth-v1w --reuse data/synth-v1   # 120 train scenes
    m23d data synth-v1 data/synth-v1x --recipe synth-v1x --reuse data/synth-v1w  # 240 train scenes
    m23d data synth-v1 data/synth-v1y --recipe synth-v1y --reuse data/synth-v1x  # 360 train scenes

Recipe: scenes split train / val / test *by scene* (40 / 5 / 10), one hand-held
sequence of 300 frames per scene rendered at the ``small`` matcher config's image
size (240x320), fragments of 25 frames, one image per 25 frames (the middle
frame), pairs with overlap >= 0.3 inside a sequence (see ``m23d.data.prepare``).
Scene seeds derive from ``SYNTH_V1.seed``; changing anything here is a new
benchmark (bump the name).

Only what training and evaluation read is kept: the raw frames are rendered to
``OUT/raw`` (colour only for the image frames), prepared into ``OUT`` (metadata,
fragments, the paired colour/depth images, intrinsics), then ``OUT/raw`` is
deleted unless ``keep_raw``. ``OUT/synth-v1.json`` records the recipe, the
counts, the build time and the library versions.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from m23d.data.prepare import PrepareConfig, PrepareReport, prepare, remove_tree
from m23d.data.synth.writer import GENERATOR_VERSION, SynthConfig, synthesize, to_jsonable
from m23d_infer.config import small_config
from m23d_infer.dataset import atomic_write_bytes, read_metadata, write_metadata
from m23d_infer.errors import DataError

_SMALL = small_config()
SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class BenchmarkRecipe:
    name: str = "synth-v1"
    seed: int = 20240923  # base seed; scene seeds are SeedSequence([seed, split_index, i])
    scenes: tuple[int, int, int] = (40, 5, 10)  # train, val, test
    frames_per_sequence: int = 300
    sequences_per_scene: int = 1
    height: int = _SMALL.image_height  # the resolution the small config trains at
    width: int = _SMALL.image_width
    prepare: PrepareConfig = field(default_factory=lambda: PrepareConfig(min_overlap=0.3))

    def scene_list(self) -> list[tuple[str, str, int]]:
        """[(split, scene name, scene seed)] in build order."""
        out = []
        for si, (split, n) in enumerate(zip(SPLITS, self.scenes)):
            for i in range(n):
                seed = int(np.random.SeedSequence([self.seed, si, i]).generate_state(1)[0])
                out.append((split, f"{split}-{i:03d}", seed))
        return out

    def synth_config(self) -> SynthConfig:
        F = self.prepare.frames_per_fragment
        return SynthConfig(
            height=self.height,
            width=self.width,
            frames_per_sequence=self.frames_per_sequence,
            sequences=self.sequences_per_scene,
            test_sequences=0,
            color_every=F,
            color_offset=self.prepare.offset(),
        )

    def sample_seed(self) -> int:
        """A held-out scene seed (no benchmark scene uses it) for ``examples/synth-sample``."""
        return int(np.random.SeedSequence([self.seed, 99, 0]).generate_state(1)[0])


SYNTH_V1 = BenchmarkRecipe()
#: synth-v1 with 3x the training scenes: the same seeds, so its first 40 train scenes and its whole
#: val and test splits are synth-v1's (``build_benchmark(..., reuse=<a synth-v1 build>)`` copies them).
#: The lite runs overfit synth-v1's 40 training scenes (docs/training/HISTORY.md §3); this is the remedy.
SYNTH_V1W = BenchmarkRecipe(name="synth-v1w", scenes=(120, 5, 10))
#: synth-v1 with 6x the training scenes (twice synth-v1w's), the same val and test: the lite model still
#: did clearly worse on new scenes than on synth-v1w's 120 (docs/training/HISTORY.md §2, generalisation).
SYNTH_V1X = BenchmarkRecipe(name="synth-v1x", scenes=(240, 5, 10))
#: synth-v1 with 9x the training scenes (synth-v1x's 240 and 120 more), the same val and test: on synth-v1x
#: the gap between train and val pairs widened again (docs/training/HISTORY.md §1, generalisation).
SYNTH_V1Y = BenchmarkRecipe(name="synth-v1y", scenes=(360, 5, 10))
#: synth-v1 with 12x the training scenes (synth-v1y's 360 and 120 more), the same val and test: on synth-v1y
#: val stopped improving while the gap between train and val pairs widened (docs/training/HISTORY.md §0).
SYNTH_V1Z = BenchmarkRecipe(name="synth-v1z", scenes=(480, 5, 10))
#: synth-v1 with 15x the training scenes (synth-v1z's 480 and 120 more), the same val and test: on synth-v1z
#: val stopped improving over two sessions while the training losses still fell (docs/training/HISTORY.md §Z).
SYNTH_V1_600 = BenchmarkRecipe(name="synth-v1-600", scenes=(600, 5, 10))
#: synth-v1 with 18x the training scenes (synth-v1-600's 600 and 120 more), the same val and test: on synth-v1-600
#: val and test were flat over the last ~21k steps while the lr decayed to 3.8e-6 (docs/training/HISTORY.md §600).
SYNTH_V1_720 = BenchmarkRecipe(name="synth-v1-720", scenes=(720, 5, 10))
RECIPES = {r.name: r for r in (SYNTH_V1, SYNTH_V1W, SYNTH_V1X, SYNTH_V1Y, SYNTH_V1Z, SYNTH_V1_600, SYNTH_V1_720)}


def describe_recipes() -> str:
    """Every recipe with its train/val/test scene counts: ``"synth-v1 (40/5/10) | synth-v1w (120/5/10) | ..."``."""
    return " | ".join(f"{r.name} ({'/'.join(map(str, r.scenes))})" for r in RECIPES.values())


def _reusable_scenes(reuse: Path, recipe: BenchmarkRecipe, scenes: list[tuple[str, str, int]]) -> set[str]:
    """Names of the ``scenes`` that the build in ``reuse`` holds with the same seed and split.

    Raises DataError when ``reuse`` is no complete build, or was built with other rendering or
    pairing settings (then none of its scenes equals this recipe's).
    """
    infos = []
    for f in sorted(reuse.glob("*.json")):
        try:
            infos.append(json.loads(f.read_text()))
        except (json.JSONDecodeError, UnicodeDecodeError):
            continue
    infos = [i for i in infos if isinstance(i, dict) and "scene_seeds" in i and "recipe" in i]
    if len(infos) != 1:
        raise DataError(f"{reuse} is not a benchmark build (expected one <name>.json written by build_benchmark)")
    info = infos[0]
    if info.get("partial") or info.get("raw_kept"):
        raise DataError(f"{reuse} is a partial build or kept its raw frames; reuse a complete build")
    mine = to_jsonable(dataclasses.asdict(recipe))
    theirs = info["recipe"]
    differ = sorted(k for k in mine if k not in ("name", "scenes") and mine[k] != theirs.get(k))
    if info.get("generator_version") != GENERATOR_VERSION:
        differ.append("generator_version")
    if differ:
        raise DataError(f"cannot reuse {reuse}: it was built with other settings ({', '.join(differ)})")
    split_of = {n: sp for sp, names in info["scenes"].items() for n in names}
    return {
        name
        for split, name, seed in scenes
        if info["scene_seeds"].get(name) == seed and split_of.get(name) == split and (reuse / name).is_dir()
    }


def _copy_scene(src: Path, dst: Path) -> None:
    """Hard-link (else copy) a prepared scene folder."""

    def link_or_copy(a, b):
        try:
            os.link(a, b)
        except OSError:
            shutil.copy2(a, b)

    shutil.copytree(src, dst, copy_function=link_or_copy, dirs_exist_ok=True)


def build_benchmark(
    out: str | Path,
    recipe: BenchmarkRecipe = SYNTH_V1,
    keep_raw: bool = False,
    progress: bool = True,
    max_scenes_per_split: int | None = None,
    overwrite: bool = False,
    reuse: str | Path | None = None,
) -> dict:
    """Build the benchmark into ``out``; returns the info written to ``out/<name>.json``.

    Args:
        max_scenes_per_split: build only the first N scenes of each split (a partial build
            to measure time; its info says ``"partial": true``).
        overwrite: rebuild into a folder that already holds a build.
        reuse: a complete build of another recipe with the same seed and rendering/pairing
            settings (e.g. synth-v1 for synth-v1w): its scenes that this recipe also has (same
            name, seed and split) are hard-linked and their pairs taken from its metadata
            instead of being rendered again. The result equals a build from nothing; its info
            lists the reused scenes, and the render/prepare counts cover the rendered ones.
    """
    out = Path(out)
    info_path = out / f"{recipe.name}.json"
    if info_path.exists() and not overwrite:
        raise DataError(f"{info_path} exists: {out} already holds a build (pass --overwrite to rebuild)")
    scenes = recipe.scene_list()
    if max_scenes_per_split is not None:
        scenes = [s for s in scenes if int(s[1].rsplit("-", 1)[1]) < max_scenes_per_split]
    reused: set[str] = set()
    if reuse is not None:
        reuse = Path(reuse)
        if reuse.resolve() == out.resolve():
            raise DataError("reuse must be another folder than out")
        reused = _reusable_scenes(reuse, recipe, scenes)
    to_build = [s for s in scenes if s[1] not in reused]
    raw = out / "raw"
    t0 = time.perf_counter()
    if to_build:
        synthesize(
            raw,
            len(to_build),
            recipe.seed,
            recipe.synth_config(),
            names=[s[1] for s in to_build],
            seeds=[s[2] for s in to_build],
            progress=progress,
            overwrite=True,
        )
    t_render = time.perf_counter() - t0
    report = (
        prepare(raw, out, recipe.prepare, scene_splits={s[1]: s[0] for s in to_build}, progress=progress)
        if to_build
        else PrepareReport(config=dataclasses.asdict(recipe.prepare))
    )
    if reused:
        _merge_reused(reuse, out, scenes, reused, report)
    t_total = time.perf_counter() - t0
    if not keep_raw:
        remove_tree(raw)
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    import open3d

    info = {
        "name": recipe.name,
        "partial": max_scenes_per_split is not None,
        "reused_from": str(reuse) if reused else None,
        "reused_scenes": sorted(reused),
        "recipe": to_jsonable(dataclasses.asdict(recipe)),
        "generator_version": GENERATOR_VERSION,
        "scenes": {sp: [s[1] for s in scenes if s[0] == sp] for sp in SPLITS},
        "pairs": report.pairs,
        "fragments": report.fragments,
        "images": report.images,
        "candidates": report.candidates,
        "overlap_histogram_candidates": report.overlap_histogram_candidates,
        "overlap_histogram_pairs": report.overlap_histogram_pairs,
        "skipped": len(report.skipped),
        "seconds": {"render": round(t_render, 1), "prepare": round(report.seconds, 1), "total": round(t_total, 1)},
        "bytes": size,
        "raw_kept": keep_raw,
        "versions": {"python": sys.version.split()[0], "numpy": np.__version__, "open3d": open3d.__version__},
        "frames_rendered": len(scenes) * recipe.sequences_per_scene * recipe.frames_per_sequence,
        "scene_seeds": {s[1]: s[2] for s in scenes},
    }
    atomic_write_bytes(info_path, (json.dumps(info, indent=1) + "\n").encode())
    return info


def _merge_reused(
    reuse: Path, out: Path, scenes: list[tuple[str, str, int]], reused: set[str], report: PrepareReport
) -> None:
    """Link the reused scenes into ``out`` and merge their pairs into its metadata, in recipe scene order."""
    order = {name: i for i, (_, name, _) in enumerate(scenes)}
    for name in sorted(reused):
        _copy_scene(reuse / name, out / name)
    for split in SPLITS:
        old = reuse / "metadata" / f"{split}.pkl"
        rows = [r for r in read_metadata(old) if r["scene_name"] in reused] if old.is_file() else []
        new = out / "metadata" / f"{split}.pkl"
        rows += read_metadata(new) if new.is_file() else []
        if not rows:
            continue
        rows.sort(key=lambda r: order[r["scene_name"]])  # stable: a scene's pairs keep their order
        write_metadata(new, rows)
        report.pairs[split] = len(rows)


if __name__ == "__main__":  # python -m m23d.data.benchmark OUT
    import argparse

    ap = argparse.ArgumentParser(description="Build the synth-v1 benchmark, or a recipe with a wider train split.")
    ap.add_argument("out")
    ap.add_argument(
        "--recipe", choices=sorted(RECIPES), default=SYNTH_V1.name, help=f"train/val/test scenes: {describe_recipes()}"
    )
    ap.add_argument("--reuse", default=None, help="a complete build whose matching scenes are linked, not rendered")
    ap.add_argument("--keep-raw", action="store_true")
    ap.add_argument("--max-scenes-per-split", type=int, default=None)
    ap.add_argument("--overwrite", action="store_true")
    a = ap.parse_args()
    print(
        json.dumps(
            build_benchmark(
                a.out,
                RECIPES[a.recipe],
                keep_raw=a.keep_raw,
                max_scenes_per_split=a.max_scenes_per_split,
                overwrite=a.overwrite,
                reuse=a.reuse,
            )["pairs"]
        )
    )
