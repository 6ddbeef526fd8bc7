"""The runtime refuses ONNX files that are not m23d models, with a message that says why."""

import json

import pytest

onnx = pytest.importorskip("onnx")
from foreign_onnx import write_identity_onnx

from m23d_infer import graph_io
from m23d_infer.config import FORMAT_VERSION, tiny_config
from m23d_infer.errors import InputFileError, ModelFormatError
from m23d_infer.graph import MatcherGraph, parse_metadata


def _good_meta(**over):
    cfg = tiny_config()
    meta = {
        graph_io.META_FORMAT: str(FORMAT_VERSION),
        graph_io.META_CONFIG: cfg.to_json(),
        graph_io.META_NEIGHBOR_LIMITS: json.dumps([10, 10, 10, 10]),
    }
    meta.update(over)
    return meta


def test_parse_good_metadata(tmp_path):
    info = parse_metadata(_good_meta(), tmp_path / "m.onnx")
    assert info.config == tiny_config() and info.neighbor_limits == (10, 10, 10, 10)


def test_missing_model_file(tmp_path):
    with pytest.raises(InputFileError, match="does not exist"):
        MatcherGraph(tmp_path / "nope.onnx")


def test_corrupt_onnx_file(tmp_path):
    p = tmp_path / "bad.onnx"
    p.write_bytes(b"\x08\x07garbage" * 100)
    with pytest.raises(ModelFormatError, match="not a loadable ONNX model"):
        MatcherGraph(p)


def test_onnx_file_of_another_model(tmp_path):
    with pytest.raises(ModelFormatError, match="without m23d metadata"):
        MatcherGraph(write_identity_onnx(tmp_path / "other.onnx"))


def test_unknown_format_version(tmp_path):
    p = write_identity_onnx(tmp_path / "v99.onnx", _good_meta(**{graph_io.META_FORMAT: "99"}))
    with pytest.raises(ModelFormatError, match="format version 99"):
        MatcherGraph(p)


def test_m23d_metadata_on_a_graph_with_other_inputs(tmp_path):
    with pytest.raises(ModelFormatError, match="graph inputs"):
        MatcherGraph(write_identity_onnx(tmp_path / "m.onnx", _good_meta()))


@pytest.mark.parametrize(
    "over, match",
    [
        ({graph_io.META_CONFIG: "{"}, "not valid JSON"),
        ({graph_io.META_NEIGHBOR_LIMITS: "[1, 2]"}, "neighbour limits"),
        ({graph_io.META_NEIGHBOR_LIMITS: "oops"}, "not valid JSON"),
    ],
)
def test_broken_metadata_values(tmp_path, over, match):
    with pytest.raises(ModelFormatError, match=match):
        parse_metadata(_good_meta(**over), tmp_path / "m.onnx")


def test_thread_spinning_follows_the_default_and_can_be_switched(tiny_model_path):
    from m23d_infer import graph

    assert graph.ALLOW_SPINNING is True
    for flag, value in ((None, "1"), (True, "1"), (False, "0")):
        g = graph.MatcherGraph(tiny_model_path, num_threads=1, allow_spinning=flag)
        entries = g.session.get_session_options().get_session_config_entry("session.intra_op.allow_spinning")
        assert entries == value


def test_memory_arena_follows_the_default_and_can_be_switched(tiny_model_path):
    from m23d_infer import graph

    assert graph.MEMORY_ARENA is True
    for flag, value in ((None, True), (True, True), (False, False)):
        g = graph.MatcherGraph(tiny_model_path, num_threads=1, memory_arena=flag)
        assert g.session.get_session_options().enable_cpu_mem_arena is value
