"""The graph cut into its cloud, image and head parts, and the Registrar's cloud cache built on it.

* The three parts give the whole graph's outputs to the bit (tiny model; the bundled one on the sample).
* A cloud registered again (same content) is reused: the same Registration, bit for bit, as a Registrar that keeps
  nothing; an array changed in place, a prior, ``cloud_cache=0`` and the LRU's evictions are not reused.
* A graph that cannot be cut runs whole, with a warning.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from stubs import assert_same_registration as _identical

from m23d_infer import Registrar, graph_io
from m23d_infer.batch import REGISTER_KEYS
from m23d_infer.cloud_cache import CloudCache, PreparedCloud, cloud_key
from m23d_infer.errors import ConfigError, ModelFormatError
from m23d_infer.graph import DEFAULT_MODEL_PATH, MatcherGraph

pytest.importorskip("onnx")


def _graph_inputs(reg: Registrar, image, cloud, K) -> dict:
    """The whole graph's inputs of one registration (captured from the Registrar's call)."""
    seen = {}
    run = reg.graph.run

    def capture(inputs):
        seen.update(inputs)
        return run(inputs)

    reg.graph.run = capture
    try:
        Registrar.register(reg, image, cloud, K)
    finally:
        del reg.graph.run
    return seen


def _same_outputs(graph: MatcherGraph, inputs: dict) -> None:
    whole = graph.run(inputs)
    cloud = graph.run_cloud(inputs)
    assert cloud is not None
    parts = graph.run_with_cloud(inputs["image"], cloud)
    assert set(parts) == set(graph_io.OUTPUT_NAMES)
    for name in graph_io.OUTPUT_NAMES:
        assert parts[name].dtype == whole[name].dtype
        np.testing.assert_array_equal(parts[name], whole[name], err_msg=name)


def test_the_parts_give_the_whole_graphs_outputs_to_the_bit(tiny_model_path, tiny_scene):
    reg = Registrar(tiny_model_path, num_threads=2, cloud_cache=0)
    _same_outputs(reg.graph, _graph_inputs(reg, *tiny_scene))
    sessions = reg.graph.parts.get().sessions
    assert all(len(s.get_inputs()) for s in sessions.values())
    assert [i.name for i in sessions["image"].get_inputs()] == ["image"]
    assert "image" not in [i.name for i in sessions["cloud"].get_inputs()]


@pytest.mark.parametrize("frame", ["sample", "tum"])
def test_the_bundled_models_parts_give_its_outputs_to_the_bit(frame, tmp_path):
    from m23d.bench.runtime import SAMPLE, TUM_FRAME, make_real_inputs

    folder = SAMPLE if frame == "sample" else TUM_FRAME
    if not DEFAULT_MODEL_PATH.is_file() or not folder.is_dir():
        pytest.skip(f"no bundled model or no {folder}")
    make_real_inputs(tmp_path / "inputs.npz", frame=str(folder))
    data = np.load(tmp_path / "inputs.npz")
    reg = Registrar(num_threads=2, cloud_cache=0)
    _same_outputs(reg.graph, _graph_inputs(reg, data["image"], data["cloud"], data["K"]))


def test_a_cloud_registered_again_is_reused_and_gives_the_same_registration(tiny_model_path, tiny_scene, monkeypatch):
    import m23d_infer.registrar as registrar_module

    image, cloud, K = tiny_scene
    plain = Registrar(tiny_model_path, num_threads=2, cloud_cache=0)
    reg = Registrar(tiny_model_path, num_threads=2)
    reference = plain.register(image, cloud, K)
    assert not reference.cloud_reused and len(plain.clouds) == 0
    shifted = np.roll(image, 9, axis=1)  # another image against the same cloud
    other_reference = plain.register(shifted, cloud, K)
    built = []
    build = registrar_module.build_point_pyramid
    monkeypatch.setattr(registrar_module, "build_point_pyramid", lambda *a: built.append(1) or build(*a))
    runs = [reg.register(image, cloud, K), reg.register(image, cloud.copy(), K), reg.register(shifted, cloud, K)]
    assert [r.cloud_reused for r in runs] == [False, True, True]
    for r in runs[:2]:
        _identical(r, reference)
    _identical(runs[2], other_reference)
    (entry,) = reg.clouds.entries()
    assert entry.features is not None  # the graph's cloud part ran once and was kept
    assert not entry.points0.flags.writeable and not entry.pyramid.neighbors[0].flags.writeable
    assert len(built) == 1 and runs[1].to_dict()["cloud_reused"] is True
    assert "cloud_reused" in REGISTER_KEYS


def test_what_is_not_reused(tiny_model_path, tiny_scene):
    image, cloud, K = tiny_scene
    reg = Registrar(tiny_model_path, num_threads=2, cloud_cache=1)
    points = np.array(cloud, copy=True)
    assert not reg.register(image, points, K).cloud_reused
    points[0, 0] += 0.01  # changed in place: another cloud
    assert not reg.register(image, points, K).cloud_reused
    assert reg.register(image, points, K).cloud_reused
    assert not reg.register(image, cloud, K).cloud_reused  # size 1: evicts the other
    assert not reg.register(image, points, K).cloud_reused
    T = np.eye(4)
    assert not reg.register(image, points, K, T_init=T).cloud_reused  # a prior crops the cloud per call
    reg.max_points = len(points) // 2  # what the preparation depends on is part of the key
    assert not reg.register(image, points, K).cloud_reused
    off = Registrar(tiny_model_path, num_threads=2, cloud_cache=0)
    assert not any(off.register(image, cloud, K).cloud_reused for _ in range(2))
    for bad in (-1, 1.5, "4", None):
        with pytest.raises(ConfigError, match="cloud_cache"):
            Registrar(tiny_model_path, cloud_cache=bad)


def test_the_lru_keeps_the_most_recently_used(tiny_model_path):
    cache = CloudCache(2)
    entries = {k: PreparedCloud(np.zeros((3, 3), np.float32), None, _Empty(), _Empty()) for k in (b"a", b"b", b"c")}
    cache.put(b"a", entries[b"a"])
    cache.put(b"b", entries[b"b"])
    assert cache.get(b"a") is entries[b"a"]  # a is now the most recent
    cache.put(b"c", entries[b"c"])
    assert cache.get(b"b") is None and cache.get(b"a") is not None and len(cache) == 2
    assert cloud_key(np.zeros((2, 3))) != cloud_key(np.zeros((3, 2))) != cloud_key(np.zeros((2, 3), np.float32))
    assert cloud_key(np.zeros((2, 3)), "a") != cloud_key(np.zeros((2, 3)), "b")


class _Empty:
    """A stand-in pyramid / patches object without arrays."""


def test_one_cloud_from_four_threads_gives_the_sequential_results(tiny_model_path, tiny_scene):
    image, cloud, K = tiny_scene
    images = [np.roll(image, 11 * i, axis=0) for i in range(8)]
    plain = Registrar(tiny_model_path, num_threads=1, cloud_cache=0)
    expected = [plain.register(im, cloud, K) for im in images]
    shared = Registrar(tiny_model_path, num_threads=1)
    with ThreadPoolExecutor(4) as pool:
        got = list(pool.map(lambda im: shared.register(im, cloud, K), images))
    for a, b in zip(got, expected):
        _identical(a, b)
    assert sum(r.cloud_reused for r in got) >= 4


def test_a_graph_that_cannot_be_cut_runs_whole_with_a_warning(tiny_model_path, tiny_scene, monkeypatch):
    import m23d_infer.graph_parts as graph_parts

    def refuse(path):
        raise ModelFormatError(f"{path}: not cut (test)")

    monkeypatch.setattr(graph_parts, "split_model", refuse)
    image, cloud, K = tiny_scene
    reg = Registrar(tiny_model_path, num_threads=2)
    first = reg.register(image, cloud, K)
    with pytest.warns(RuntimeWarning, match="not reused"):
        second = reg.register(image, cloud, K)
    third = reg.register(image, cloud, K)
    assert second.cloud_reused and third.cloud_reused  # the preparation still is
    _identical(second, first)
    _identical(third, first)
