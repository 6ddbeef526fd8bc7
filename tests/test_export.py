"""ONNX export: ORT vs PyTorch at two image sizes and two cloud sizes, metadata, errors, CLI."""

import json

import numpy as np
import pytest
import torch

onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

from foreign_onnx import write_identity_onnx

from m23d.export import VerifyCase, build_metadata, export_checkpoint, export_matcher, relative_error
from m23d.models import build_matcher, save_checkpoint
from m23d_infer import graph_io
from m23d_infer.config import FORMAT_VERSION, MatcherConfig, small_config, tiny_config
from m23d_infer.errors import ConfigError, ExportError
from m23d_infer.graph import read_model_info

SMALL_LIMITS = (20, 26, 29, 33)  # what calibration gives on the synthetic 4k cloud


@pytest.fixture(scope="module")
def small_export(tmp_path_factory):
    torch.manual_seed(0)
    cfg = small_config()
    m = build_matcher(cfg)
    ckpt = tmp_path_factory.mktemp("export") / "small.pt"
    save_checkpoint(ckpt, m, SMALL_LIMITS, {"training_data": "random init (test)"})
    cases = [VerifyCase(240, 320, 3000, 0, seed=1), VerifyCase(160, 240, 2000, 3, seed=2)]
    report = export_checkpoint(ckpt, ckpt.with_suffix(".onnx"), verify=True, cases=cases)
    return cfg, report


@pytest.mark.slow  # both tests of the `small` export: its fixture alone takes over 20 s
def test_small_model_matches_pytorch_at_two_sizes(small_export):
    cfg, report = small_export
    assert report.path.is_file() and report.verified
    cases = {r.case for r in report.verification}
    assert len(cases) == 2
    assert {r.output for r in report.verification} == set(graph_io.OUTPUT_NAMES)
    shapes = {(r.case, r.output): r.shape for r in report.verification}
    assert shapes[("240x320, 3000 pts", "pcd_fine")] == (3000, cfg.points.fine_dim)
    assert shapes[("160x240, 2000 pts, K-3", "img_fine")] == (1, cfg.image.fine_dim, 80, 120)
    for row in report.verification:
        assert row.rel_error <= 1e-4, row
    assert "worst relative error per output" in report.table()


@pytest.mark.slow
def test_metadata_is_readable_by_the_runtime(small_export):
    cfg, report = small_export
    info = read_model_info(report.path)
    assert info.config == cfg
    assert info.neighbor_limits == SMALL_LIMITS
    assert info.format_version == FORMAT_VERSION
    assert info.provenance["training_data"] == "random init (test)"
    assert info.provenance["export"]["exporter"] == report.exporter
    assert info.metadata["m23d_image_size"] == "240x320"
    assert json.loads(info.metadata["m23d_radii_m"]) == pytest.approx(list(cfg.points.radii()))
    model = onnx.load(str(report.path), load_external_data=False)
    assert [i.name for i in model.graph.input] == graph_io.input_names(cfg.points.num_stages)
    assert [o.name for o in model.graph.output] == list(graph_io.OUTPUT_NAMES)
    dims = [d.dim_param for d in model.graph.input[0].type.tensor_type.shape.dim]
    assert dims[2:] == ["height", "width"]
    # the inference graph: the strided blocks' max pooling is a ReduceMax, not the training path (ArgMax + gathers)
    ops = [n.op_type for n in model.graph.node]
    assert ops.count("ReduceMax") >= cfg.points.num_stages - 1 and "ArgMax" not in ops


def test_build_metadata_keys():
    cfg = tiny_config()
    meta = build_metadata(cfg, (1, 2, 3, 4), {"training_data": "x"})
    assert meta[graph_io.META_FORMAT] == str(FORMAT_VERSION)
    assert json.loads(meta[graph_io.META_NEIGHBOR_LIMITS]) == [1, 2, 3, 4]
    assert MatcherConfig.from_json(meta[graph_io.META_CONFIG]) == cfg
    assert meta["m23d_training_data"] == "x"
    assert json.loads(meta["m23d_matching"])["coarse_topk"] == cfg.matching.coarse_topk
    assert all(isinstance(v, str) for v in meta.values())


def test_relative_error_definition():
    ref = np.array([0.5, -1.0, 0.25])
    assert relative_error(ref + np.array([0, 1e-3, 0]), ref) == pytest.approx((1e-3, 1e-3))
    assert relative_error(np.full(3, np.nan), ref)[1] == float("inf")
    assert relative_error(ref[:2], ref)[1] == float("inf")


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("tiny") / "tiny.pt"
    save_checkpoint(path, build_matcher(tiny_config()), (16, 20, 24, 28))
    return path


def test_verification_failure_raises_and_keeps_no_model(tiny_ckpt, tmp_path):
    out = tmp_path / "t.onnx"
    with pytest.raises(ExportError, match="disagrees with PyTorch"):
        export_checkpoint(tiny_ckpt, out, cases=[VerifyCase(160, 160, 600)], tolerance=0.0)
    assert not out.exists() and (tmp_path / "t.unverified.onnx").exists()


def test_bad_arguments(tiny_ckpt, tmp_path):
    m = build_matcher(tiny_config())
    with pytest.raises(ExportError, match="unknown exporter"):
        export_matcher(m, tiny_config(), (1, 1, 1, 1), tmp_path / "x.onnx", exporter="magic")
    with pytest.raises(ExportError, match="not the given"):
        export_matcher(m, small_config(), (1, 1, 1, 1), tmp_path / "x.onnx")
    with pytest.raises(ExportError, match="neighbor_limits"):
        export_matcher(m, tiny_config(), (1, 1), tmp_path / "x.onnx")
    with pytest.raises(ExportError, match="opset >= 18"):
        export_matcher(m, tiny_config(), (1, 1, 1, 1), tmp_path / "x.onnx", exporter="dynamo", opset=17)
    # no opset: each exporter gets its own (dynamo passes the opset check and stops at the next one)
    with pytest.raises(ExportError, match="not the given"):
        export_matcher(m, small_config(), (1, 1, 1, 1), tmp_path / "x.onnx", exporter="dynamo")


def test_cli_export(tiny_ckpt, tmp_path):
    import typer
    from typer.testing import CliRunner

    from m23d.cli.export_cmd import export

    app = typer.Typer()
    app.command()(export)
    app.command("noop")(lambda: None)  # two commands: typer keeps "export" as a sub-command
    runner = CliRunner()
    out = tmp_path / "cli.onnx"
    res = runner.invoke(app, ["export", str(tiny_ckpt), "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert out.is_file() and "rel err" in res.stdout
    res = runner.invoke(app, ["export", str(tmp_path / "missing.pt"), "--no-verify"])
    assert res.exit_code == 2
    assert "does not exist" in res.output and "Traceback" not in res.output


def test_cli_export_stores_matching_settings(tiny_ckpt, tmp_path):
    import typer
    from typer.testing import CliRunner

    from m23d.cli.export_cmd import export

    app = typer.Typer()
    app.command()(export)
    app.command("noop")(lambda: None)
    runner = CliRunner()
    out = tmp_path / "tuned.onnx"
    res = runner.invoke(
        app,
        [
            "export",
            str(tiny_ckpt),
            "-o",
            str(out),
            "--no-verify",
            "--set",
            "fine_topk=2",
            "--set",
            "pnp_reprojection_px=6.5",
        ],
    )
    assert res.exit_code == 0, res.output
    info = read_model_info(out)
    base = tiny_config().matching
    assert (info.config.matching.fine_topk, info.config.matching.pnp_reprojection_px) == (2, 6.5)
    assert info.config.matching.coarse_topk == base.coarse_topk  # the others are the checkpoint's
    assert info.provenance["matching_overrides"] == {"fine_topk": 2, "pnp_reprojection_px": 6.5}
    assert info.provenance["checkpoint"] == str(tiny_ckpt)  # the path, not a bare "last.pt"
    for bad, message in (
        (["--set", "fine_top=2"], "FIELD=VALUE"),
        (["--set", "fine_topk=1,2"], "one value"),
        (["--set", "fine_topk=x"], "int values"),
    ):
        res = runner.invoke(app, ["export", str(tiny_ckpt), "-o", str(tmp_path / "bad.onnx"), "--no-verify", *bad])
        assert res.exit_code == 2 and message in res.output and "Traceback" not in res.output, res.output
        assert not (tmp_path / "bad.onnx").exists()

    # an ONNX input is copied with the new settings: same graph bytes, overrides accumulate
    copy = tmp_path / "retuned.onnx"
    res = runner.invoke(app, ["export", str(out), "-o", str(copy), "--set", "min_inliers=12"])
    assert res.exit_code == 0, res.output
    info2 = read_model_info(copy)
    assert (info2.config.matching.min_inliers, info2.config.matching.fine_topk) == (12, 2)
    assert info2.provenance["matching_overrides"] == {"fine_topk": 2, "pnp_reprojection_px": 6.5, "min_inliers": 12}
    assert info2.neighbor_limits == info.neighbor_limits
    assert onnx.load(str(copy)).graph == onnx.load(str(out)).graph
    res = runner.invoke(app, ["export", str(out), "-o", str(tmp_path / "same.onnx")])
    assert res.exit_code == 2 and "--set" in res.output and not (tmp_path / "same.onnx").exists()


def test_export_refuses_outputs_that_would_lose_a_file(tiny_ckpt, tmp_path):
    """The checkpoint, the source model, a folder or a non-.onnx path: refused before any work, nothing lost."""
    import typer
    from typer.testing import CliRunner

    from m23d.cli.export_cmd import export
    from m23d.export import copy_with_matching
    from m23d_infer.errors import InputFileError

    before = tiny_ckpt.read_bytes()
    with pytest.raises(ExportError, match=".onnx file"):
        export_checkpoint(tiny_ckpt, tiny_ckpt, verify=False)
    assert tiny_ckpt.read_bytes() == before
    (tmp_path / "folder.onnx").mkdir()
    with pytest.raises(InputFileError, match="is a folder"):
        export_checkpoint(tiny_ckpt, tmp_path / "folder.onnx", verify=False)
    model = export_checkpoint(tiny_ckpt, tmp_path / "m.onnx", verify=False).path
    model_bytes = model.read_bytes()
    with pytest.raises(ExportError, match="the file it is made from"):
        copy_with_matching(model, model, {"fine_topk": 2})
    assert model.read_bytes() == model_bytes
    app = typer.Typer()
    app.command()(export)
    app.command("noop")(lambda: None)
    res = CliRunner().invoke(app, ["export", str(model), "-o", str(model), "--set", "fine_topk=2"])
    assert res.exit_code == 2 and "made from" in res.output and "Traceback" not in res.output, res.output
    assert model.read_bytes() == model_bytes


def test_a_checkpoint_whose_config_cannot_be_built_is_a_config_error(tmp_path):
    from m23d.models.checkpoint import load_checkpoint

    data = torch.load(
        save_checkpoint(tmp_path / "t.pt", build_matcher(tiny_config()), (16, 20, 24, 28)), weights_only=True
    )
    data["config"]["image"]["stem_dim"] = "8"  # a hand edit: a string where an int goes
    torch.save(data, tmp_path / "edited.pt")
    with pytest.raises(ConfigError, match="can be built"):
        load_checkpoint(tmp_path / "edited.pt")


def test_copy_with_matching_refuses_other_models(tmp_path):
    from m23d.export import copy_with_matching
    from m23d_infer.errors import ModelFormatError

    other = write_identity_onnx(tmp_path / "other.onnx")
    with pytest.raises(ModelFormatError, match="without m23d metadata"):
        copy_with_matching(other, tmp_path / "copy.onnx", {"fine_topk": 2})
    assert not (tmp_path / "copy.onnx").exists()


def test_with_matching_refuses_unknown_fields():
    cfg = tiny_config().with_matching(coarse_topk=5)
    assert cfg.matching.coarse_topk == 5 and cfg.points == tiny_config().points
    with pytest.raises(ConfigError, match="coarse_top"):
        tiny_config().with_matching(coarse_top=5)


def test_identity_of_initializer_is_inlined():
    from onnx import TensorProto, helper, numpy_helper

    from m23d.export.onnx_export import inline_initializer_identities

    w = numpy_helper.from_array(np.ones(2, np.float32), "w")
    nodes = [helper.make_node("Identity", ["w"], ["w2"]), helper.make_node("Add", ["x", "w2"], ["y"])]
    graph = helper.make_graph(
        nodes,
        "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [2])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [2])],
        [w],
    )
    assert inline_initializer_identities(graph) == 1
    assert [n.op_type for n in graph.node] == ["Add"] and list(graph.node[0].input) == ["x", "w"]
