"""The project's fixed-seed synthetic benchmark, ``synth-v1``.

One command rebuilds it from nothing but the repository::

    m23d data synth-v1 data/synth-v1          # or: python -m m23d.data.benchmark data/synth-v1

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
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from m23d.data.prepare import PrepareConfig, prepare, remove_tree
from m23d.data.synth.writer import GENERATOR_VERSION, SynthConfig, to_jsonable, synthesize
from m23d_infer.config import small_config
from m23d_infer.dataset import atomic_write_bytes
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
        return SynthConfig(height=self.height, width=self.width, frames_per_sequence=self.frames_per_sequence,
                           sequences=self.sequences_per_scene, test_sequences=0,
                           color_every=F, color_offset=self.prepare.offset())

    def sample_seed(self) -> int:
        """A held-out scene seed (no benchmark scene uses it) for ``examples/synth-sample``."""
        return int(np.random.SeedSequence([self.seed, 99, 0]).generate_state(1)[0])


SYNTH_V1 = BenchmarkRecipe()


def build_benchmark(out: str | Path, recipe: BenchmarkRecipe = SYNTH_V1, keep_raw: bool = False, progress: bool = True,
                    max_scenes_per_split: int | None = None, overwrite: bool = False) -> dict:
    """Build the benchmark into ``out``; returns the info written to ``out/<name>.json``.

    Args:
        max_scenes_per_split: build only the first N scenes of each split (a partial build
            to measure time; its info says ``"partial": true``).
        overwrite: rebuild into a folder that already holds a build.
    """
    out = Path(out)
    info_path = out / f"{recipe.name}.json"
    if info_path.exists() and not overwrite:
        raise DataError(f"{info_path} exists: {out} already holds a build (pass --overwrite to rebuild)")
    scenes = recipe.scene_list()
    if max_scenes_per_split is not None:
        scenes = [s for s in scenes if int(s[1].rsplit("-", 1)[1]) < max_scenes_per_split]
    raw = out / "raw"
    t0 = time.perf_counter()
    synth_info = synthesize(raw, len(scenes), recipe.seed, recipe.synth_config(), names=[s[1] for s in scenes],
                            seeds=[s[2] for s in scenes], progress=progress, overwrite=True)
    t_render = time.perf_counter() - t0
    report = prepare(raw, out, recipe.prepare, scene_splits={s[1]: s[0] for s in scenes}, progress=progress)
    t_total = time.perf_counter() - t0
    if not keep_raw:
        remove_tree(raw)
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    import open3d

    info = {
        "name": recipe.name, "partial": max_scenes_per_split is not None,
        "recipe": to_jsonable(dataclasses.asdict(recipe)), "generator_version": GENERATOR_VERSION,
        "scenes": {sp: [s[1] for s in scenes if s[0] == sp] for sp in SPLITS},
        "pairs": report.pairs, "fragments": report.fragments, "images": report.images, "candidates": report.candidates,
        "overlap_histogram_candidates": report.overlap_histogram_candidates,
        "overlap_histogram_pairs": report.overlap_histogram_pairs,
        "skipped": len(report.skipped),
        "seconds": {"render": round(t_render, 1), "prepare": round(report.seconds, 1), "total": round(t_total, 1)},
        "bytes": size, "raw_kept": keep_raw,
        "versions": {"python": sys.version.split()[0], "numpy": np.__version__, "open3d": open3d.__version__},
        "frames_rendered": len(scenes) * recipe.sequences_per_scene * recipe.frames_per_sequence,
        "scene_seeds": {s[1]: s[2] for s in scenes},
    }
    del synth_info
    atomic_write_bytes(info_path, (json.dumps(info, indent=1) + "\n").encode())
    return info


if __name__ == "__main__":  # python -m m23d.data.benchmark OUT
    import argparse

    ap = argparse.ArgumentParser(description="Build the synth-v1 benchmark.")
    ap.add_argument("out")
    ap.add_argument("--keep-raw", action="store_true")
    ap.add_argument("--max-scenes-per-split", type=int, default=None)
    ap.add_argument("--overwrite", action="store_true")
    a = ap.parse_args()
    print(json.dumps(build_benchmark(a.out, keep_raw=a.keep_raw, max_scenes_per_split=a.max_scenes_per_split,
                                     overwrite=a.overwrite)["pairs"]))
