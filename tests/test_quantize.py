"""int8 precision mode: `m23d quantize` / quantize_model writes a loadable m23d model that says what it is."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

pytest.importorskip("onnx")

from foreign_onnx import write_identity_onnx

from m23d.cli.app import app
from m23d.export.quantize import META_PRECISION, OP_SETS, quantize_model
from m23d_infer import Registrar
from m23d_infer.errors import ConfigError, ExportError, InputFileError, ModelFormatError
from m23d_infer.graph import MatcherGraph, read_model_info
from m23d_infer.preprocess.image import prepare_image
from m23d_infer.preprocess.pyramid import build_point_pyramid, voxel_downsample


def _feeds(info, scene):
    image, cloud, K = scene
    cfg = info.config
    pyramid = build_point_pyramid(voxel_downsample(cloud, cfg.points.voxel_size), cfg.points, info.neighbor_limits)
    return {"image": prepare_image(image, K, cfg.image_size()).tensor, **pyramid.graph_inputs()}


@pytest.mark.parametrize("ops", sorted(OP_SETS))
def test_quantised_model_is_int8_and_close_to_fp32(tiny_model_path, tiny_scene, tmp_path, ops):
    import onnx

    out = tmp_path / f"q-{ops}.onnx"
    report = quantize_model(tiny_model_path, out, ops=ops)
    assert report.output == out  # (no size check: for the tiny model the scales outweigh the int8 savings)
    op_types = {n.op_type for n in onnx.load(str(out)).graph.node}
    assert "DynamicQuantizeLinear" in op_types and "MatMulInteger" in op_types
    assert ("ConvInteger" in op_types) == (ops == "all")

    fp32, int8 = MatcherGraph(tiny_model_path, num_threads=1), MatcherGraph(out, num_threads=1)
    assert int8.info.config == fp32.info.config and int8.info.neighbor_limits == fp32.info.neighbor_limits
    assert int8.info.metadata[META_PRECISION].startswith("int8-dynamic:")
    assert int8.info.provenance["precision"]["ops"] == list(OP_SETS[ops])
    assert META_PRECISION not in fp32.info.metadata
    feeds = _feeds(fp32.info, tiny_scene)
    a, b = fp32.run(feeds), int8.run(feeds)
    for name in ("img_coarse", "pcd_coarse"):
        assert a[name].shape == b[name].shape
        cos = np.sum(a[name] * b[name], -1) / (np.linalg.norm(a[name], axis=-1) * np.linalg.norm(b[name], axis=-1))
        assert np.median(cos) > 0.9, (name, np.median(cos))  # int8 weights perturb, not replace, the output


def test_registrar_runs_a_quantised_model(tiny_model_path, tiny_scene, tmp_path):
    out = quantize_model(tiny_model_path, tmp_path / "q.onnx").output
    result = Registrar(out, num_threads=1).register(*tiny_scene)
    assert result.T_cam_from_cloud.shape == (4, 4) and np.isfinite(result.T_cam_from_cloud).all()


def test_quantize_refuses_bad_sources(tiny_model_path, tmp_path):
    q = quantize_model(tiny_model_path, tmp_path / "q.onnx").output
    with pytest.raises(ExportError, match="already quantised"):
        quantize_model(q, tmp_path / "qq.onnx")
    with pytest.raises(ConfigError, match="unknown op set"):
        quantize_model(tiny_model_path, tmp_path / "x.onnx", ops="conv-only")
    with pytest.raises(InputFileError):
        quantize_model(tmp_path / "missing.onnx", tmp_path / "x.onnx")
    with pytest.raises(ModelFormatError):
        quantize_model(write_identity_onnx(tmp_path / "other.onnx"), tmp_path / "x.onnx")
    assert not (tmp_path / "x.onnx").exists() and not list(tmp_path.glob("tmp*.onnx"))


def test_cli_quantize(tiny_model_path, tmp_path):
    runner = CliRunner()
    out = tmp_path / "q.onnx"
    res = runner.invoke(app, ["quantize", str(tiny_model_path), "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert "int8" in res.output and read_model_info(out).metadata[META_PRECISION] == "int8-dynamic:MatMul,Gemm"
    res = runner.invoke(app, ["quantize", str(out), "-o", str(tmp_path / "qq.onnx")])
    assert res.exit_code == 2 and "already quantised" in res.output


@pytest.mark.slow
def test_bench_precision_reports_every_variant(tiny_model_path, tmp_path):
    from m23d.bench.bench_precision import format_table, main

    out = tmp_path / "p.json"
    main(
        [
            "--model",
            str(tiny_model_path),
            "--threads",
            "1",
            "--runs",
            "1",
            "--warmup",
            "0",
            "--points",
            "1500",
            "--cache",
            str(tmp_path),
            "--out",
            str(out),
        ]
    )
    results = json.loads(out.read_text())
    assert set(results["variants"]) == {"fp32"} | {f"int8-{k}" for k in OP_SETS}
    for row in results["variants"].values():
        assert row["timing"]["1"]["graph_s"] > 0 and row["graph_speedup"]["1"] > 0
    assert results["variants"]["fp32"]["graph_speedup"]["1"] == 1.0
    assert "int8-matmul" in format_table(results)


def test_quantize_never_replaces_its_source_and_reports_its_size(tiny_model_path, tmp_path):
    import shutil

    src = tmp_path / "fp32.onnx"
    shutil.copy(tiny_model_path, src)
    before = src.read_bytes()
    for out in (src, tmp_path / "q.int8"):
        with pytest.raises(ExportError, match="made from|.onnx file"):
            quantize_model(src, out)
    assert src.read_bytes() == before and not (tmp_path / "q.int8").exists()
    report = quantize_model(src, tmp_path / "q.onnx")
    assert report.source_bytes == len(before) and report.output_bytes == (tmp_path / "q.onnx").stat().st_size


def test_a_copy_of_a_quantised_model_still_says_it_is_int8(tiny_model_path, tmp_path):
    from m23d.export import copy_with_matching

    q = quantize_model(tiny_model_path, tmp_path / "q.onnx").output
    copy = copy_with_matching(q, tmp_path / "q-tuned.onnx", {"fine_topk": 2})
    info = read_model_info(copy)
    assert info.metadata[META_PRECISION] == read_model_info(q).metadata[META_PRECISION]
    assert info.config.matching.fine_topk == 2
    with pytest.raises(ExportError, match="already quantised"):
        quantize_model(copy, tmp_path / "qq.onnx")
