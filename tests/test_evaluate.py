"""evaluate() end to end on a tiny synthetic split, with stub registrars (the metric plumbing)."""

import json

import numpy as np
import pytest
import typer
from stubs import StubRegistration
from typer.testing import CliRunner

from m23d.data.benchmark import BenchmarkRecipe, build_benchmark
from m23d_infer.dataset import load_pair, metadata_root, read_metadata, write_metadata
from m23d_infer.errors import DataError, InputShapeError
from m23d_infer.evaluate import evaluate
from m23d_infer.metrics import backproject_pixels


def _rot_x(deg):
    a = np.radians(deg)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


class StubRegistrar:
    """Returns, for the i-th call, ground-truth correspondences and ``T_gt @ delta`` (pairs in metadata order)."""

    def __init__(self, pkl, delta=np.eye(4), mode="ok"):
        entries = read_metadata(pkl)
        root = metadata_root(pkl)
        self.pairs = [load_pair(e, root) for e in entries]
        self.delta, self.mode, self.calls, self.depths = delta, mode, 0, []

    def register(self, image, cloud, K, depth=None):
        p = self.pairs[self.calls]
        self.calls += 1
        self.depths.append(depth)
        assert image.shape == p.image.shape and np.allclose(K, p.K)
        if self.mode == "raise":
            raise InputShapeError("stub refuses this pair")
        v, u = np.nonzero(p.depth > 0)
        pix = np.stack([u, v], 1)[::7].astype(float)
        X = backproject_pixels(pix, p.depth[pix[:, 1].astype(int), pix[:, 0].astype(int)], K)
        T = p.T_cam_from_cloud
        pts = (X - T[:3, 3]) @ T[:3, :3]
        if self.mode == "identity-failure":  # the Registrar's "no pose found" placeholder
            return StubRegistration(np.eye(4), pix, pts, success=False, reason="pnp failed", pose_found=False)
        return StubRegistration(T @ self.delta, pix, pts)


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    recipe = BenchmarkRecipe(name="eval-tiny", scenes=(0, 0, 2), frames_per_sequence=50, height=24, width=32)
    info = build_benchmark(out / "b", recipe, progress=False)
    assert info["pairs"]["test"] >= 2
    return out / "b" / "metadata" / "test.pkl"


def test_evaluate_end_to_end_with_a_near_gt_stub(split, tmp_path):
    delta = np.eye(4)
    delta[:3, :3] = _rot_x(0.5)
    delta[:3, 3] = [0.02, 0.0, 0.0]
    stub = StubRegistrar(split, delta)
    rep = evaluate(split, stub, out_json=tmp_path / "r.json", progress=False)
    n = len(read_metadata(split))
    assert stub.calls == n and all(d is None for d in stub.depths)  # no depth by default
    assert len(rep.per_scene) == 2 and rep.mean.pairs == n
    assert rep.mean.ir == pytest.approx(1.0) and rep.mean.fmr == 1.0 and rep.mean.rr == 1.0
    assert rep.mean.rre_deg == pytest.approx(0.5, abs=1e-6) and rep.mean.rte_m == pytest.approx(0.02, abs=1e-9)
    table = rep.table()
    for s in ("Inlier Ratio", "Feature Matching Recall", "Registration Recall", "RRE", "RTE", "Mean", *rep.per_scene):
        assert s in table
    lines = table.splitlines()  # metric names left-aligned, every line as wide as the header
    assert lines[2].startswith("Pairs ") and len({len(x) for x in lines}) == 1
    js = json.loads((tmp_path / "r.json").read_text())
    assert len(js["pairs"]) == n and js["mean"]["rr"] == 1.0
    assert {"rmse", "inlier_ratio", "rre_deg", "rte_m", "timings", "seconds"} <= set(js["pairs"][0])


def test_evaluate_failures(split):
    far = np.eye(4)
    far[:3, 3] = [0.5, 0, 0]
    rep = evaluate(split, StubRegistrar(split, far), progress=False, use_depth=True)
    assert rep.mean.rr == 0.0 and rep.mean.ir == pytest.approx(1.0) and np.isnan(rep.mean.rre_deg)
    assert "-" in rep.table()
    accepted = [p for p in rep.pairs if p.registrar_success]  # poses 0.5 m off: every accepted one is wrong
    assert accepted
    assert rep.acceptance() == {"pairs": len(rep.pairs), "accepted": len(accepted), "accepted_wrong": len(accepted)}
    rep = evaluate(split, StubRegistrar(split, mode="identity-failure"), progress=False)
    assert rep.mean.rr == 0.0 and all(p.T_est is None and p.registrar_success is False for p in rep.pairs)
    assert rep.acceptance()["accepted"] == 0 and rep.summary_dict()["acceptance"]["accepted_wrong"] == 0
    rep = evaluate(split, StubRegistrar(split, mode="raise"), progress=False, limit=1)
    assert len(rep.pairs) == 1 and not rep.pairs[0].registered and "stub refuses" in rep.pairs[0].reason


def test_use_depth_passes_the_depth(split):
    stub = StubRegistrar(split)
    evaluate(split, stub, progress=False, use_depth=True, limit=2)
    assert all(d is not None and d.ndim == 2 for d in stub.depths)


def test_missing_file_is_named_before_any_registration(split, tmp_path):
    rows = read_metadata(split)
    rows[-1] = {**rows[-1], "cloud_file": "test-001/seq-01/fragment-999.npy"}
    bad = split.parent / "bad.pkl"
    write_metadata(bad, rows)
    stub = StubRegistrar(split)
    with pytest.raises(DataError, match="fragment-999.npy"):
        evaluate(bad, stub, progress=False)
    assert stub.calls == 0
    from m23d.cli.eval_cmd import eval_command

    app = typer.Typer()
    app.command()(eval_command)
    app.command("other")(lambda: None)  # keep typer in multi-command mode
    res = CliRunner().invoke(app, ["eval-command", str(bad), "--quiet"])
    assert res.exit_code == 2 and "fragment-999.npy" in res.output and "Traceback" not in res.output


def test_an_unwritable_out_file_is_refused_before_any_registration(split, tmp_path):
    from m23d_infer.errors import InputFileError

    stub = StubRegistrar(split)
    (tmp_path / "a-folder").mkdir()
    with pytest.raises(InputFileError, match="is a folder"):
        evaluate(split, stub, progress=False, out_json=tmp_path / "a-folder")
    (tmp_path / "a-file").write_text("")
    with pytest.raises(InputFileError, match="cannot write"):
        evaluate(split, stub, progress=False, out_json=tmp_path / "a-file" / "results.json")
    assert stub.calls == 0


def test_evaluate_with_the_real_registrar_runs(tiny_registrar, tmp_path):
    """The real Registrar (random tiny model, 160x160) over a tiny square synthetic split: plumbing only."""
    recipe = BenchmarkRecipe(name="eval-real", scenes=(0, 0, 1), frames_per_sequence=50, height=40, width=40)
    build_benchmark(tmp_path / "b", recipe, progress=False)
    pkl = tmp_path / "b" / "metadata" / "test.pkl"
    rep = evaluate(pkl, tiny_registrar, out_json=tmp_path / "r.json", progress=False, limit=2)
    assert len(rep.pairs) == 2
    for p in rep.pairs:
        assert p.registrar_success in (True, False) and p.num_correspondences >= 0 and 0 <= p.inlier_ratio <= 1
        assert "total" in p.timings
    assert "Mean" in rep.table()
    written = json.loads((tmp_path / "r.json").read_text())
    assert written["pairs"][0]["timings"]
    # the results name the model they came from, with its exported provenance
    assert written["model"]["file"] == str(tiny_registrar.graph.info.path)
    assert written["model"]["provenance"] == json.loads(json.dumps(tiny_registrar.graph.info.provenance))
    assert written["model"]["matching"]["refine_radius_px"] == tiny_registrar.config.matching.refine_radius_px


def test_evaluate_summary_only_json(split, tmp_path):
    rep = evaluate(split, StubRegistrar(split), out_json=tmp_path / "s.json", progress=False, out_pairs=False)
    written = json.loads((tmp_path / "s.json").read_text())
    assert "pairs" not in written and written["model"] == {}  # a stub registrar has no m23d model
    assert written["mean"]["pairs"] == rep.mean.pairs and set(written["per_scene"]) == set(rep.per_scene)


def test_evaluate_every_kth_pair(split):
    from m23d_infer.errors import DataError

    n = len(read_metadata(split))
    report = evaluate(split, StubRegistrar(split), progress=False, every=2)
    assert [p.index for p in report.pairs] == list(range((n + 1) // 2))
    with pytest.raises(DataError, match="every must be >= 1"):
        evaluate(split, StubRegistrar(split), progress=False, every=0)


def test_evaluate_end_to_end_with_a_real_registrar(tmp_path, tiny_registrar):
    """The whole path: rendered split -> Registrar (random tiny model, ONNX Runtime) -> metrics table."""
    recipe = BenchmarkRecipe(name="eval-e2e", scenes=(0, 0, 1), frames_per_sequence=50, height=160, width=160)
    info = build_benchmark(tmp_path / "b", recipe, progress=False)
    assert info["pairs"]["test"] >= 1
    report = evaluate(
        tmp_path / "b" / "metadata" / "test.pkl", tiny_registrar, out_json=tmp_path / "r.json", progress=False
    )
    assert len(report.pairs) == info["pairs"]["test"]
    assert 0.0 <= report.mean.ir <= 1.0 and 0.0 <= report.mean.rr <= 1.0
    assert "Registration Recall" in report.table() and json.loads((tmp_path / "r.json").read_text())["pairs"]


def test_the_pose_options_and_the_colours_reach_the_registrar(split, tmp_path):
    from m23d_infer.dataset import colors_path

    class Recorder(StubRegistrar):
        def register(self, image, cloud, K, depth=None, **options):
            self.options.append(options)
            return super().register(image, cloud, K, depth)

    entries, root = read_metadata(split), metadata_root(split)
    with pytest.raises(DataError, match="no colours"):
        evaluate(split, Recorder(split), progress=False, depth_pose=True, cloud_colors=True, limit=1)
    for e in entries:  # colour every cloud of the split
        n = len(load_pair(e, root).cloud)
        np.save(colors_path(root / e["cloud_file"]), np.full((n, 4), 200, np.uint8))
    try:
        for flags, keys in [
            ({"depth_pose": True}, {"depth_pose"}),
            ({"depth_pose": True, "cloud_colors": True}, {"depth_pose", "cloud_colors"}),
            ({"depth_pose": True, "color_pose": True}, {"depth_pose", "color_pose", "cloud_colors"}),
            ({"color_pose": True}, {"color_pose", "cloud_colors"}),
        ]:
            reg = Recorder(split)
            reg.options = []
            report = evaluate(split, reg, progress=False, **flags)
            assert all(set(o) == keys for o in reg.options), flags
            assert report.summary_dict()["cloud_colors"] == ("cloud_colors" in keys)
            assert all(d is not None for d in reg.depths) == ("depth_pose" in keys)
    finally:
        for e in entries:
            colors_path(root / e["cloud_file"]).unlink(missing_ok=True)
