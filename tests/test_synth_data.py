"""7-Scenes layout, determinism, the sensor model, trajectories and textures of the synthetic data."""

import hashlib
import json

import numpy as np
import pytest

from m23d.data.synth import SynthConfig, synthesize
from m23d.data.synth.layout import generate_layout
from m23d.data.synth.sensor import ColourSensorConfig, DepthSensorConfig, simulate_colour, simulate_depth
from m23d.data.synth.textures import PROCEDURAL, Material, TextureAtlas, periodic_noise
from m23d.data.synth.trajectory import TrajectoryConfig, handheld_trajectory
from m23d_infer.errors import DataError

TINY = dict(height=24, width=32, frames_per_sequence=3, sequences=2, photo_textures=False)


def _digest(root):
    h = hashlib.sha256()
    for f in sorted(p for p in root.rglob("*") if p.is_file()):
        h.update(str(f.relative_to(root)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def test_7scenes_layout_and_determinism(tmp_path):
    cfg = SynthConfig(**TINY)
    synthesize(tmp_path / "a", 1, seed=5, cfg=cfg, progress=False)
    synthesize(tmp_path / "b", 1, seed=5, cfg=cfg, progress=False)
    synthesize(tmp_path / "c", 1, seed=6, cfg=cfg, progress=False)
    s = tmp_path / "a" / "scene-0000"
    assert (s / "camera-intrinsics.txt").is_file()
    assert (s / "TrainSplit.txt").read_text() == "sequence1\n"
    assert (s / "TestSplit.txt").read_text() == "sequence2\n"
    for seq in ("seq-01", "seq-02"):
        for i in range(3):
            for kind in ("color.png", "depth.png", "pose.txt"):
                assert (s / seq / f"frame-{i:06d}.{kind}").is_file()
    T = np.loadtxt(s / "seq-01" / "frame-000000.pose.txt")
    assert (
        T.shape == (4, 4)
        and np.allclose(T[3], [0, 0, 0, 1])
        and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
    )
    assert not any(p.name.startswith(".tmp") for p in (tmp_path / "a").iterdir())
    assert json.loads((tmp_path / "a" / "synth-info.json").read_text())["seed"] == 5
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b")
    assert _digest(tmp_path / "a") != _digest(tmp_path / "c")


def test_colour_only_on_selected_frames_and_same_depth(tmp_path):
    full = SynthConfig(**{**TINY, "sequences": 1, "test_sequences": 0, "frames_per_sequence": 4})
    sparse = SynthConfig(
        **{**TINY, "sequences": 1, "test_sequences": 0, "frames_per_sequence": 4, "color_every": 2, "color_offset": 1}
    )
    synthesize(tmp_path / "full", 1, 3, full, progress=False)
    synthesize(tmp_path / "sparse", 1, 3, sparse, progress=False)
    seq = tmp_path / "sparse" / "scene-0000" / "seq-01"
    assert [f.name for f in sorted(seq.glob("*.color.png"))] == ["frame-000001.color.png", "frame-000003.color.png"]
    for i in range(4):  # depth does not depend on whether colour was rendered
        a = (tmp_path / "full" / "scene-0000" / "seq-01" / f"frame-{i:06d}.depth.png").read_bytes()
        assert a == (seq / f"frame-{i:06d}.depth.png").read_bytes()


def test_existing_scene_is_refused(tmp_path):
    cfg = SynthConfig(**TINY)
    synthesize(tmp_path, 1, 0, cfg, progress=False)
    with pytest.raises(DataError, match="already exists"):
        synthesize(tmp_path, 1, 0, cfg, progress=False)


def test_depth_noise_grows_with_depth_squared_and_is_quantised():
    rng = np.random.default_rng(0)
    cfg = DepthSensorConfig(holes=False, disparity_subpixel=1e9)  # isolate the axial noise
    z1, z4 = np.full((200, 200), 1.0), np.full((200, 200), 4.0)
    cos = np.ones_like(z1)
    d1 = simulate_depth(z1, cos, rng, cfg) / 1000.0
    d4 = simulate_depth(z4, cos, rng, cfg) / 1000.0

    def s(z):
        return cfg.sigma_a + cfg.sigma_b * (z - cfg.sigma_z0) ** 2

    assert abs(d1.std() - s(1.0)) < 0.25 * s(1.0)
    assert abs(d4.std() - s(4.0)) < 0.1 * s(4.0)
    assert d4.std() > 5 * d1.std()
    # Kinect disparity quantisation: depth takes few distinct values far away
    q = simulate_depth(
        np.linspace(3.0, 3.1, 1000)[None], np.ones((1, 1000)), rng, DepthSensorConfig(holes=False, sigma_a=0, sigma_b=0)
    )
    assert len(np.unique(q)) < 10


def test_depth_holes_range_and_grazing():
    rng = np.random.default_rng(1)
    cfg = DepthSensorConfig(noise=False, speckle=0.0)
    z = np.full((50, 50), 2.0)
    z[:, :10] = 7.0  # beyond max range
    z[:, 40:] = np.inf  # nothing hit
    cos = np.ones_like(z)
    cos[:25, 10:40] = np.cos(np.radians(88))  # grazing
    d = simulate_depth(z, cos, rng, cfg)
    assert d.dtype == np.uint16
    assert np.all(d[:, :10] == 0) and np.all(d[:, 40:] == 0)
    assert np.all(d[:25, 10:40] == 0)
    assert np.all(d[30:, 15:35] == 2000)  # away from the edges: exact mm
    ideal = simulate_depth(np.full((4, 4), 1.23456), np.ones((4, 4)), rng, DepthSensorConfig.ideal())
    assert np.all(ideal == 1235)


def test_colour_noise_and_ideal():
    img = np.full((20, 20, 3), 0.5, np.float32)
    a = simulate_colour(img, np.random.default_rng(0), ColourSensorConfig.ideal())
    assert np.all(a == 128)
    b = simulate_colour(img, np.random.default_rng(0), ColourSensorConfig(blur_probability=0))
    assert 1.0 < b.astype(float).std() < 3.5


@pytest.fixture(scope="module")
def layout():
    return generate_layout(np.random.default_rng(11), photos=None)


def test_trajectory_is_smooth_inside_the_room_and_looks_at_things(layout):
    cfg = TrajectoryConfig()
    P = handheld_trajectory(layout, 120, np.random.default_rng(2), cfg)
    assert P.shape == (120, 4, 4)
    R = P[:, :3, :3]
    assert np.allclose(np.einsum("nij,nkj->nik", R, R), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1.0)
    step = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1)
    assert step.max() < 0.03  # < 0.9 m/s at 30 fps
    cosang = np.einsum("nij,nij->n", R[1:], R[:-1])  # trace(R_i^T R_{i+1})
    ang = np.degrees(np.arccos(np.clip((cosang - 1) / 2, -1, 1)))
    assert ang.max() < 4.0
    W, D, Hh = layout.room
    c = P[:, :3, 3]
    assert np.all((c[:, 0] > 0) & (c[:, 0] < W) & (c[:, 1] > 0) & (c[:, 1] < D) & (c[:, 2] > 0.5) & (c[:, 2] < Hh))
    # the camera looks roughly horizontally (hand-held), never straight up
    assert np.all(P[:, 2, 2] < 0.9)


def test_procedural_textures_tile_seamlessly():
    rng = np.random.default_rng(0)
    for name, fn in PROCEDURAL.items():
        t = fn(rng)
        assert t.shape == (256, 256, 3) and t.dtype == np.float32 and 0 <= t.min() and t.max() <= 1
        for tt in (t, t.transpose(1, 0, 2)):  # the wrap-around seam is no worse than the worst inner edge
            inner = np.abs(np.diff(tt, axis=1)).mean(axis=(0, 2)).max()
            wrap = np.abs(tt[:, 0] - tt[:, -1]).mean()
            assert wrap <= inner + 0.01, name
    n = periodic_noise(rng)
    assert abs(n.mean()) < 1e-5 and abs(n.std() - 1) < 1e-4
    assert np.abs(n[:, 0] - n[:, -1]).mean() < 2 * np.abs(np.diff(n, axis=1)).mean()


def test_atlas_lookup_scale_and_mips():
    tex = np.zeros((256, 256, 3), np.float32)
    tex[:128, :128] = 1.0  # top-left quarter white
    atlas = TextureAtlas([Material(tex, (2.0, 2.0), "q")])
    uv = np.array([[0.5, 1.5], [1.5, 0.5], [2.5, 3.5]])  # (u, v) metres; v is "up"
    c = atlas.lookup(np.zeros(3, np.int64), uv, np.full(3, 1e-4))
    assert np.allclose(c[:, 0], [1.0, 0.0, 1.0])  # texture repeats every 2 m
    far = atlas.lookup(np.zeros(1, np.int64), np.array([[0.5, 1.5]]), np.array([10.0]))
    assert np.allclose(far[0, 0], 0.25, atol=1e-6)  # coarsest mip = average


def test_cli_synth_takes_its_defaults_from_synth_config(tmp_path):
    """`m23d data synth` restates no default: what it is not told comes from SynthConfig."""
    from typer.testing import CliRunner

    from m23d.cli.data_cmds import data_app

    res = CliRunner().invoke(
        data_app, ["synth", str(tmp_path / "a"), "--frames", "2", "--size", "48x64", "--no-shadows", "--quiet"]
    )
    assert res.exit_code == 0, res.output
    written = json.loads((tmp_path / "a" / "synth-info.json").read_text())["config"]
    default = SynthConfig()
    assert (written["height"], written["width"], written["frames_per_sequence"]) == (48, 64, 2)
    assert (written["sequences"], written["test_sequences"]) == (default.sequences, default.test_sequences)
    res = CliRunner().invoke(
        data_app,
        [
            "synth",
            str(tmp_path / "b"),
            "--frames",
            "2",
            "--sequences",
            "1",
            "--size",
            "48x64",
            "--no-shadows",
            "--quiet",
        ],
    )
    assert res.exit_code == 0, res.output
    written = json.loads((tmp_path / "b" / "synth-info.json").read_text())["config"]
    assert (written["sequences"], written["test_sequences"]) == (1, 0)
