"""Fragment colours (m23d.data.fragment_colors, m23d data colors): from the block's frames, never from an image's."""

import numpy as np
import pytest
from typer.testing import CliRunner

from m23d.data.fragment_colors import build_fragment_colors, color_points
from m23d_infer.dataset import colors_path, load_pair, read_metadata
from m23d_infer.errors import DataError
from tests.test_own_depth import prepared  # noqa: F401  (the fixture: 5 frames, blocks of 2, images 0, 2, 4)


def test_color_points_takes_visible_points_only():
    K = np.array([[50.0, 0, 15.5], [0, 50.0, 11.5], [0, 0, 1]])
    color = np.zeros((24, 32, 3), np.uint8)
    color[..., 0] = 200
    depth = np.full((24, 32), 2.0)
    pts = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 3.0], [10.0, 0.0, 2.0], [0.0, 0.0, 2.01]])
    out = color_points(pts, [(color, depth, np.eye(4))], K)
    assert out.dtype == np.uint8 and out.shape == (4, 4)
    assert tuple(out[0]) == (200, 0, 0, 255) and tuple(out[3]) == (200, 0, 0, 255)  # on the surface (1 cm)
    assert out[1, 3] == 0  # behind the surface the frame sees
    assert out[2, 3] == 0  # outside the image
    two = color_points(pts[:1], [(color, depth, np.eye(4)), (np.full_like(color, 100), depth, np.eye(4))], K)
    assert tuple(two[0]) == (150, 50, 50, 255)  # the mean over the frames that see it


def test_fragments_are_coloured_without_the_images_frames(prepared):  # noqa: F811
    root, raw, _ = prepared
    info = build_fragment_colors(root, ["train"], raw, exclude_frames=0, progress=False)
    entries = read_metadata(root / "metadata" / "train.pkl")
    clouds = sorted({e["cloud_file"] for e in entries})
    assert info["fragments"] == len(clouds) and info["excluded_frames"] == len({e["image_frame"] for e in entries})
    shown = {e["image_frame"] for e in entries}
    for e in entries:
        pair = load_pair(e, root)
        assert pair.cloud_colors is not None and pair.cloud_colors.shape == (len(pair.cloud), 4)
        a, b = e["fragment_frames"]
        if set(range(a, b + 1)) <= shown:  # every frame of the block is an image: nothing may colour it
            assert (pair.cloud_colors[:, 3] == 0).all()
        else:
            seen = pair.cloud_colors[:, 3] > 0
            assert seen.mean() > 0.5 and (pair.cloud_colors[seen, :3] == 100).all()
    # the neighbours of every image are left out too: here that is every frame
    build_fragment_colors(root, ["train"], raw, exclude_frames=1, progress=False)
    assert all((np.load(colors_path(root / c))[:, 3] == 0).all() for c in clouds)


def test_fragment_colors_check_the_poses_and_the_split(prepared, tmp_path):  # noqa: F811
    root, raw, _ = prepared
    with pytest.raises(DataError, match="nope.pkl does not exist"):
        build_fragment_colors(root, ["nope"], raw, progress=False)
    with pytest.raises(DataError, match="no frames"):
        build_fragment_colors(root, ["train"], tmp_path / "elsewhere", progress=False)
    pose = raw / "scene" / "seq-01" / "frame-000002.pose.txt"  # image 2 is paired with block {0, 1}'s fragment
    T = np.loadtxt(pose)
    T[0, 3] += 0.3
    np.savetxt(pose, T)
    assert any(
        e["image_frame"] == 2 and e["fragment_frames"][0] == 0 for e in read_metadata(root / "metadata" / "train.pkl")
    )
    with pytest.raises(DataError, match="differs from the raw frames' poses"):
        build_fragment_colors(root, ["train"], raw, progress=False)


def test_cli_data_colors_and_eval_without_colours(prepared):  # noqa: F811
    from m23d.cli.app import app

    root, raw, _ = prepared
    r = CliRunner().invoke(app, ["eval", str(root / "metadata" / "train.pkl"), "--color-pose", "--quiet"])
    assert r.exit_code != 0 and "m23d data colors" in r.output
    r = CliRunner().invoke(app, ["data", "colors", str(root), "--split", "train", "--raw", str(raw), "--quiet"])
    assert r.exit_code == 0, r.output
    assert "coloured" in r.output and "frames left out" in r.output
