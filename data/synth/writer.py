"""Render synthetic scenes into the 7-Scenes raw layout.

Layout written under OUT (one folder per scene)::

    OUT/<scene>/camera-intrinsics.txt          3x3 K (pixel-centre convention)
    OUT/<scene>/TrainSplit.txt, TestSplit.txt  "sequence1" ... lines, as in 7-Scenes
    OUT/<scene>/seq-01/frame-000000.color.png  RGB (8 bit)
    OUT/<scene>/seq-01/frame-000000.depth.png  depth in millimetres (uint16), 0 = none
    OUT/<scene>/seq-01/frame-000000.pose.txt   4x4 camera-to-world (T_world_from_cam)
    OUT/synth-info.json                        generator settings and per-scene seeds

A scene is rendered into ``OUT/.tmp-<scene>`` and renamed when complete, so an
interrupted run never leaves a half-written scene. Output is deterministic for a
given seed (and library versions): layouts, trajectories and every frame's noise
come from generators seeded by (scene seed, purpose, sequence, frame).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from m23d.data.synth.camera import intrinsics_for_size
from m23d.data.synth.layout import SceneLayout, generate_layout
from m23d.data.synth.render import Renderer
from m23d.data.synth.sensor import ColourSensorConfig, DepthSensorConfig
from m23d.data.synth.textures import PhotoBank
from m23d.data.synth.trajectory import TrajectoryConfig, handheld_trajectory
from m23d_infer.dataset import INTRINSICS_FILE, atomic_write_bytes
from m23d_infer.errors import DataError
from m23d_infer.progress import progress_bar

#: Version of the generator; bump when a change alters the rendered data.
GENERATOR_VERSION = 1


@dataclass(frozen=True)
class SynthConfig:
    """What ``m23d data synth`` renders."""

    height: int = 480  # image size (px)
    width: int = 640
    frames_per_sequence: int = 500  # 30 fps-like spacing (trajectory.fps)
    sequences: int = 2  # sequences (camera paths) per scene
    test_sequences: int = 1  # the last this-many sequences are listed in TestSplit.txt
    color_every: int = 1  # write color.png for frames with index % color_every == color_offset (1: all)
    color_offset: int = 0
    shadows: bool = True  # shadow rays towards the lights
    photo_textures: bool = True  # scikit-image sample photos as textures (needs scikit-image)
    depth: DepthSensorConfig = field(default_factory=DepthSensorConfig)
    colour: ColourSensorConfig = field(default_factory=ColourSensorConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)

    def check(self) -> None:
        if self.height < 8 or self.width < 8:
            raise DataError(f"image size {self.height}x{self.width} is too small")
        if self.frames_per_sequence < 1 or self.sequences < 1:
            raise DataError("need at least one sequence of at least one frame")
        if not 0 <= self.test_sequences <= self.sequences:
            raise DataError(f"test_sequences must be in [0, {self.sequences}]")
        if self.color_every < 1 or not 0 <= self.color_offset < self.color_every:
            raise DataError("color_every must be >= 1 and 0 <= color_offset < color_every")


def scene_seeds(seed: int, count: int) -> list[int]:
    """Independent 32-bit seeds for scenes 0..count-1 of a run with ``seed``."""
    return [int(np.random.SeedSequence([seed, i]).generate_state(1)[0]) for i in range(count)]


def build_scene(scene_seed: int, photo_textures: bool = True) -> SceneLayout:
    """The layout of the scene with this seed (resolution-independent)."""
    photos = PhotoBank() if photo_textures else None
    return generate_layout(np.random.default_rng([scene_seed, 0]), photos)


def sequence_poses(layout: SceneLayout, scene_seed: int, sequence: int, cfg: SynthConfig) -> np.ndarray:
    """(F, 4, 4) T_world_from_cam of a scene's sequence (0-based)."""
    return handheld_trajectory(
        layout, cfg.frames_per_sequence, np.random.default_rng([scene_seed, 1, sequence]), cfg.trajectory
    )


def frame_rng(scene_seed: int, sequence: int, frame: int) -> np.random.Generator:
    return np.random.default_rng([scene_seed, 2, sequence, frame])


def _write_png(path: Path, img: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", img)
    if not ok:  # pragma: no cover
        raise DataError(f"cannot encode {path}")
    path.write_bytes(buf.tobytes())


def _pose_text(T: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.9e}" for v in row) + "\n" for row in T)


def render_scene(out: Path, name: str, scene_seed: int, cfg: SynthConfig, bar=None) -> dict:
    """Render one scene into ``out/name`` (via ``out/.tmp-name``). Returns the scene's info dict."""
    cfg.check()
    out = Path(out)
    final = out / name
    tmp = out / f".tmp-{name}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    layout = build_scene(scene_seed, cfg.photo_textures)
    renderer = Renderer(layout, shadows=cfg.shadows)
    K = intrinsics_for_size(cfg.height, cfg.width)
    np.savetxt(tmp / INTRINSICS_FILE, K, fmt="%.9f")
    n_train = cfg.sequences - cfg.test_sequences
    (tmp / "TrainSplit.txt").write_text("".join(f"sequence{k + 1}\n" for k in range(n_train)))
    (tmp / "TestSplit.txt").write_text("".join(f"sequence{k + 1}\n" for k in range(n_train, cfg.sequences)))
    for s in range(cfg.sequences):
        seq_dir = tmp / f"seq-{s + 1:02d}"
        seq_dir.mkdir()
        poses = sequence_poses(layout, scene_seed, s, cfg)
        for i, T in enumerate(poses):
            color = i % cfg.color_every == cfg.color_offset
            fr = renderer.render(
                T, K, cfg.height, cfg.width, frame_rng(scene_seed, s, i), cfg.depth, cfg.colour, color=color
            )
            stem = seq_dir / f"frame-{i:06d}"
            if color:
                _write_png(stem.with_name(stem.name + ".color.png"), fr.color[..., ::-1])
            _write_png(stem.with_name(stem.name + ".depth.png"), fr.depth_mm)
            stem.with_name(stem.name + ".pose.txt").write_text(_pose_text(T))
            if bar is not None:
                bar.update(1)
    if final.exists():
        shutil.rmtree(final)
    tmp.rename(final)
    return {
        "name": name,
        "seed": scene_seed,
        "room_m": [round(v, 4) for v in layout.room],
        "triangles": layout.mesh.num_triangles,
        "materials": len(layout.materials),
        "items": len(layout.description),
    }


def synthesize(
    out: str | Path,
    num_scenes: int,
    seed: int,
    cfg: SynthConfig = SynthConfig(),
    names: list[str] | None = None,
    seeds: list[int] | None = None,
    progress: bool = True,
    overwrite: bool = False,
) -> dict:
    """Render ``num_scenes`` scenes into ``out`` in the 7-Scenes raw layout.

    Args:
        out: output folder (created).
        num_scenes: number of scenes.
        seed: run seed; scene i's seed is ``scene_seeds(seed, n)[i]`` unless ``seeds`` is given.
        cfg: what to render.
        names: scene folder names (default ``scene-0000`` ...).
        seeds: explicit per-scene seeds.
        progress: show a progress bar (frames).
        overwrite: replace scene folders that already exist (else it is an error).

    Returns:
        the info dict also written to ``out/synth-info.json``.
    """
    cfg.check()
    if num_scenes < 1:
        raise DataError("--scenes must be >= 1")
    out = Path(out)
    names = names or [f"scene-{i:04d}" for i in range(num_scenes)]
    seeds = seeds or scene_seeds(seed, num_scenes)
    if len(names) != num_scenes or len(seeds) != num_scenes:
        raise DataError("names and seeds must have one entry per scene")
    if not overwrite:
        for n in names:
            if (out / n).exists():
                raise DataError(f"{out / n} already exists; choose an empty folder or pass --overwrite")
    out.mkdir(parents=True, exist_ok=True)
    import open3d

    info = {
        "generator": "m23d.data.synth",
        "generator_version": GENERATOR_VERSION,
        "seed": seed,
        "numpy": np.__version__,
        "open3d": open3d.__version__,
        "config": to_jsonable(dataclasses.asdict(cfg)),
        "scenes": [],
    }
    total = num_scenes * cfg.sequences * cfg.frames_per_sequence
    with progress_bar(total=total, desc="render", unit="frame", enabled=progress) as bar:
        for n, s in zip(names, seeds):
            bar.set_postfix_str(n)
            info["scenes"].append(render_scene(out, n, s, cfg, bar))
    atomic_write_bytes(out / "synth-info.json", (json.dumps(info, indent=1) + "\n").encode())
    return info


def to_jsonable(x):
    if isinstance(x, dict):
        return {k: to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    return x
