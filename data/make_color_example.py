"""The colour pose's example: one real photo and a coloured fragment of other frames (``examples/tum-color``).

    python -m m23d.data.make_color_example datasets/real --out examples/tum-color

From a real split prepared by ``m23d data real`` and coloured by ``m23d data colors``: the pair of TUM fr1/rpy's
``IMAGE_FRAME`` (a photo 15 s after the fragment's frames, so no pixel of it coloured the cloud) with the fragment of
frames ``FRAGMENT_FRAMES``. Writes ``image.jpg`` (the frame's JPEG, byte for byte), ``cloud.ply`` (the fragment's
coloured points, all of them: the colour pose needs the density; binary float32 xyz + uint8 RGB), ``K.txt`` and
``gt_pose.txt`` (camera-from-cloud). TUM RGB-D is CC BY 4.0 (Sturm et al., IROS 2012); ``README.md`` credits it.
Until 2026-12-18 the fragment was that of frames 25-49: the same photo's colour pose there is right but has 64 PnP
inliers, below the rule calibrated since (110); against frames 50-74 it has 167.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import numpy as np

from m23d_infer.dataset import INTRINSICS_FILE, load_pair, read_metadata
from m23d_infer.errors import DataError

SCENE = "tum-fr1-rpy"
IMAGE_FRAME = 302
FRAGMENT_FRAMES = [50, 74]
CREDIT = """# A real photo and a coloured cloud of other frames (the colour pose's example)

`image.jpg` is frame {image} of TUM RGB-D `freiburg1_rpy` (every second frame, as in `../shared/realdata`);
`cloud.ply` is the fragment fused from the depth of frames {a}-{b} (about 15 s earlier), coloured by the colour
images of those frames (never by `image.jpg`), {n} points; `K.txt` the ROS default intrinsics the split uses;
`gt_pose.txt` the motion-capture ground truth, camera-from-cloud. Made by `python -m m23d.data.make_color_example`.

    m23d register examples/tum-color/image.jpg examples/tum-color/cloud.ply -k examples/tum-color/K.txt --color-pose

Licence: TUM RGB-D is CC BY 4.0. J. Sturm, N. Engelhard, F. Endres, W. Burgard, D. Cremers: "A Benchmark for the
Evaluation of RGB-D SLAM Systems", IROS 2012.
"""


def write_float32_ply(path: Path, points: np.ndarray, colors: np.ndarray) -> None:
    """A binary little-endian PLY of (N, 3) float32 x y z and (N, 3) uint8 red green blue (15 bytes a point)."""
    rows = np.empty(len(points), dtype=[("xyz", "<f4", 3), ("rgb", "u1", 3)])
    rows["xyz"], rows["rgb"] = points, colors
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(points)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    path.write_bytes(header.encode() + rows.tobytes())


def make_color_example(root: str | Path, out: str | Path, split: str = "val") -> Path:
    """Write the example (module docstring) from ``root/metadata/<split>.pkl``; returns ``out``.

    Raises:
        DataError: the pair is not in the split, or its fragment has no colours (run ``m23d data colors``).
    """
    root, out = Path(root), Path(out)
    entries = read_metadata(root / "metadata" / f"{split}.pkl")
    entry = next(
        (
            e
            for e in entries
            if e["scene_name"] == SCENE and e["image_frame"] == IMAGE_FRAME and e["fragment_frames"] == FRAGMENT_FRAMES
        ),
        None,
    )
    if entry is None:
        raise DataError(f"{split}.pkl has no pair of {SCENE} frame {IMAGE_FRAME} with fragment {FRAGMENT_FRAMES}")
    pair = load_pair(entry, root)
    if pair.cloud_colors is None:
        raise DataError(f"{entry['cloud_file']} has no colours: run `m23d data colors {root} --split {split}`")
    seen = pair.cloud_colors[:, 3] > 0
    pts, cols = pair.cloud[seen], pair.cloud_colors[seen, :3]
    out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(root / entry["image_file"], out / "image.jpg")
    write_float32_ply(out / "cloud.ply", pts, cols)
    shutil.copyfile(root / SCENE / INTRINSICS_FILE, out / "K.txt")
    np.savetxt(out / "gt_pose.txt", pair.T_cam_from_cloud)
    a, b = FRAGMENT_FRAMES
    (out / "README.md").write_text(CREDIT.format(image=IMAGE_FRAME, a=a, b=b, n=len(pts)))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m m23d.data.make_color_example", description=__doc__.split("\n\n")[0])
    ap.add_argument("root", help="the real data root (m23d data real, then m23d data colors)")
    ap.add_argument("--out", default="examples/tum-color")
    args = ap.parse_args(argv)
    print(f"wrote {make_color_example(args.root, args.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
