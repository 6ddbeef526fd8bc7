"""`m23d register-batch` and batch evaluation: manifests, the resumable JSONL results file, failed pairs,
and the same results through a local Ray instance (1-2 workers, one instance shared by the module) as
through the sequential loop, a worker process that exits mid-run included."""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from m23d.cli.app import app
from m23d_infer.batch import (
    REGISTER_KEYS,
    BatchItem,
    RegistrarSpec,
    SequentialEngine,
    evaluate_batch,
    read_done_ids,
    read_manifest,
    register_batch,
)
from m23d_infer.dataset import write_metadata
from m23d_infer.errors import DataError
from m23d_infer.evaluate import evaluate

SAMPLE = Path(__file__).resolve().parents[1] / "examples" / "synth-sample"
#: 1 ORT thread and a 4,000-point cap: the same bits in every worker, and quick.
SPEC = RegistrarSpec(num_threads=1, max_points=4000)
IDS = ["s0", "s1", "s2", "broken"]
LINE_KEYS = {"id", "error", "warnings", *REGISTER_KEYS}
HAVE_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(not HAVE_RAY, reason="ray is not installed (pip install 'm23d[scale]')")


def _runner() -> CliRunner:
    try:
        return CliRunner(mix_stderr=False)  # click < 8.2
    except TypeError:
        return CliRunner()


@pytest.fixture(scope="module")
def manifest(tmp_path_factory) -> Path:
    """A CSV of three copies of the bundled sample (relative paths, one with its depth) and a broken pair
    (a truncated PNG)."""
    root = tmp_path_factory.mktemp("batch")
    for i in range(3):
        shutil.copytree(SAMPLE, root / f"copy{i}")
    (root / "copy2" / "cut.png").write_bytes((SAMPLE / "image.png").read_bytes()[:2000])
    rows = ["id,image,cloud,intrinsics,depth"]
    rows += [f"s{i},copy{i}/image.png,copy{i}/cloud.ply,copy{i}/K.txt," for i in range(3)]
    rows[1] += "copy0/depth.png"
    rows.append("broken,copy2/cut.png,copy2/cloud.ply,copy2/K.txt,")
    path = root / "frames.csv"
    path.write_text("\n".join(rows) + "\n")
    return path


@pytest.fixture(scope="module")
def items(manifest):
    return read_manifest(manifest)


@pytest.fixture(scope="module")
def seq_engine():
    with SequentialEngine(SPEC) as engine:
        yield engine


@pytest.fixture(scope="module")
def sequential(items, seq_engine, tmp_path_factory) -> dict[str, dict]:
    """The sequential run's lines by id."""
    out = tmp_path_factory.mktemp("seq") / "results.jsonl"
    summary = register_batch(items, out, seq_engine, progress=False)
    assert (summary.total, summary.done, summary.failed, summary.skipped) == (4, 4, 1, 0)
    return _lines(out)


def _lines(path) -> dict[str, dict]:
    recs = [json.loads(line) for line in Path(path).read_text().splitlines()]
    by_id = {r["id"]: r for r in recs}
    assert len(by_id) == len(recs), "duplicate ids in the results"
    return by_id


#: What depends on the run, not the pair: the timings, and whether the worker had registered the pair's cloud before.
RUN_KEYS = ("timings", "cloud_reused")


def _same(a: dict, b: dict) -> bool:
    """Equal lines up to RUN_KEYS (the poses bit for bit: JSON floats round-trip)."""
    return {k: v for k, v in a.items() if k not in RUN_KEYS} == {k: v for k, v in b.items() if k not in RUN_KEYS}


# --------------------------------------------------------------------------- manifests
def test_manifest_formats_give_the_same_pairs(manifest, items, tmp_path):
    assert [it.id for it in items] == IDS
    assert items[0].depth == str(manifest.parent / "copy0" / "depth.png") and items[1].depth is None
    assert all(Path(it.image).is_absolute() for it in items)
    jsonl = manifest.with_suffix(".jsonl")
    rows = [
        {
            "image": Path(it.image).relative_to(manifest.parent).as_posix(),
            "cloud": it.cloud,
            "intrinsics": it.intrinsics,
            "id": it.id,
        }
        | ({"depth": it.depth} if it.depth else {})
        for it in items
    ]
    jsonl.write_text("\n".join(json.dumps(r) for r in rows) + "\n\n")
    assert read_manifest(jsonl) == items
    (manifest.parent / "frames.json").write_text(json.dumps(rows, indent=1))
    assert read_manifest(manifest.parent / "frames.json") == items
    assert read_manifest(manifest, use_depth=False)[0].depth is None

    pose = " ".join(map(str, np.eye(4).reshape(-1)))
    csv = tmp_path / "m.csv"
    csv.write_text(f"image,cloud,intrinsics,init_pose\na.png,b.ply,K.txt,{pose}\nc.png,d.ply,K.txt,\n")
    got = read_manifest(csv)
    assert [g.id for g in got] == ["0", "1"] and got[0].init_pose == np.eye(4).tolist() and got[1].init_pose is None
    for body, what in [
        ("image,cloud\na,b\n", "intrinsics"),
        ("id,image,cloud,intrinsics\nx,a,b,c\nx,d,e,f\n", "twice"),
        ("image,cloud,intrinsics,init_pose\na,b,c,1 2 3\n", "init_pose"),
    ]:
        csv.write_text(body)
        with pytest.raises(DataError, match=what):
            read_manifest(csv)


def test_a_metadata_pickle_is_a_manifest(tmp_path):
    split = _sample_split(tmp_path)
    got = read_manifest(split)
    assert [g.id for g in got] == ["0", "1", "2", "3"] and all(Path(g.depth).is_file() for g in got)
    assert got[0].intrinsics.endswith("scene-a/camera-intrinsics.txt") and Path(got[0].image).is_file()
    assert all(g.depth is None for g in read_manifest(split, use_depth=False))


# --------------------------------------------------------------------------- the sequential loop
def test_one_line_per_pair_with_the_keys_of_register_json(sequential, items):
    assert list(sequential) and set(sequential) == set(IDS)
    from m23d_infer.batch import load_item

    img, pts, K, dep = load_item(items[1])
    direct = SPEC.build().register(img, pts, K, depth=dep).to_dict()
    for rid, rec in sequential.items():
        assert set(rec) == LINE_KEYS, rid
    assert set(direct) == set(REGISTER_KEYS)
    assert _same(sequential["s1"], {"id": "s1", **direct, "error": None, "warnings": []})
    broken = sequential["broken"]
    assert broken["success"] is False and broken["T_cam_from_cloud"] is None
    assert broken["error"].startswith("InputFileError:") and "truncated" in broken["error"]


def test_a_rerun_skips_what_is_done_and_discards_a_partial_last_line(items, seq_engine, sequential, tmp_path):
    out = tmp_path / "r.jsonl"
    lines = [json.dumps(sequential[i]) for i in ("s0", "broken", "s2")]
    out.write_text(lines[0] + "\n" + lines[1] + "\n" + lines[2][: len(lines[2]) // 2])  # killed while writing s2
    assert read_done_ids(out) == {"s0", "broken"} and out.read_text().endswith("}\n")
    seen = []
    summary = register_batch(items, out, seq_engine, progress=False, on_record=seen.append)
    assert [r["id"] for r in seen] == ["s1", "s2"] and (summary.skipped, summary.done) == (2, 2)
    got = _lines(out)
    assert set(got) == set(IDS) and all(_same(got[i], sequential[i]) for i in IDS)
    assert register_batch(items, out, seq_engine, progress=False).done == 0  # all done: nothing runs


def test_an_interrupted_run_resumes_without_duplicates(items, seq_engine, sequential, tmp_path):
    out = tmp_path / "r.jsonl"

    def stop(rec):
        raise KeyboardInterrupt  # Ctrl-C right after the first line

    with pytest.raises(KeyboardInterrupt):
        register_batch(items, out, seq_engine, progress=False, on_record=stop)
    assert len(_lines(out)) == 1
    register_batch(items, out, seq_engine, progress=False)
    got = _lines(out)
    assert sorted(got) == sorted(IDS) and all(_same(got[i], sequential[i]) for i in IDS)


def test_a_file_that_is_not_a_results_file_is_refused(items, seq_engine, tmp_path):
    out = tmp_path / "notes.jsonl"
    out.write_text("my notes\n")
    with pytest.raises(DataError, match="line 1"):
        register_batch(items, out, seq_engine, progress=False)
    assert out.read_text() == "my notes\n"


def test_a_second_run_on_the_same_results_file_is_refused(items, seq_engine, tmp_path):
    from m23d_infer.batch import JsonlWriter
    from m23d_infer.errors import InputFileError

    out = tmp_path / "r.jsonl"
    with JsonlWriter(out):  # a run in progress
        with pytest.raises(InputFileError, match="another run"):
            register_batch(items, out, seq_engine, progress=False)


def test_cli_register_batch(manifest, tmp_path):
    small = manifest.parent / "two.csv"  # s1 and the broken pair
    small.write_text("\n".join(manifest.read_text().splitlines()[i] for i in (0, 2, 4)) + "\n")
    out = tmp_path / "out.jsonl"
    res = _runner().invoke(app, ["register-batch", str(small), "-o", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    assert "2 of 2 pairs registered" in res.stderr and "1 failed" in res.stderr
    assert set(_lines(out)) == {"s1", "broken"}
    res = _runner().invoke(app, ["register-batch", str(small), "-o", str(out), "--quiet"])
    assert res.exit_code == 0 and "0 of 2 pairs registered (2 already done)" in res.stderr, res.output


# --------------------------------------------------------------------------- batch evaluation
def _sample_split(root: Path) -> Path:
    """A 2-scene split of the sample: the sample twice, its mirror image (a wrong pose), its cloud in
    millimetres (the registrar refuses it)."""
    from m23d_infer.io.readers import read_cloud, read_pose

    T = read_pose(SAMPLE / "gt_pose.txt")
    entries = []
    for scene in ("scene-a", "scene-b"):
        d = root / scene
        d.mkdir(parents=True, exist_ok=True)
        shutil.copy(SAMPLE / "K.txt", d / "camera-intrinsics.txt")
        for name in ("image.png", "depth.png", "cloud.ply"):
            shutil.copy(SAMPLE / name, d / name)
    image = cv2.imread(str(SAMPLE / "image.png"))
    cv2.imwrite(str(root / "scene-b" / "mirror.png"), np.ascontiguousarray(image[:, ::-1]))
    np.save(root / "scene-b" / "mm.npy", 1000 * read_cloud(SAMPLE / "cloud.ply"))
    for scene, img, cloud in [
        ("scene-a", "image.png", "cloud.ply"),
        ("scene-a", "image.png", "cloud.ply"),
        ("scene-b", "mirror.png", "cloud.ply"),
        ("scene-b", "image.png", "mm.npy"),
    ]:
        entries.append(
            {
                "scene_name": scene,
                "image_file": f"{scene}/{img}",
                "depth_file": f"{scene}/depth.png",
                "cloud_file": f"{scene}/{cloud}",
                "overlap": 0.75,
                "cloud_to_image": T,
            }
        )
    write_metadata(root / "metadata" / "test.pkl", entries)
    return root / "metadata" / "test.pkl"


def _report_bits(report) -> str:
    """The report as text without the run times and the model record (floats as repr: every bit)."""
    d = report.to_dict()
    for k in ("seconds", "model"):
        d.pop(k)
    for p in d["pairs"]:
        p.pop("seconds"), p.pop("timings")
    return json.dumps(d, sort_keys=True)


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    return _sample_split(tmp_path_factory.mktemp("split"))


@pytest.fixture(scope="module")
def sequential_report(split):
    report = evaluate(split, SPEC.build(), progress=False)
    reasons = [p.reason for p in report.pairs]
    assert reasons[3].startswith("InputShapeError:") and report.mean.pairs == 4
    return report


def test_batch_eval_on_the_sequential_engine_is_the_sequential_eval(split, seq_engine, sequential_report, tmp_path):
    report = evaluate_batch(split, seq_engine, out_json=tmp_path / "r.json", progress=False)
    assert _report_bits(report) == _report_bits(sequential_report)
    assert report.model == sequential_report.model
    assert json.loads((tmp_path / "r.json").read_text())["mean"]["pairs"] == 4


# --------------------------------------------------------------------------- on a local Ray instance
@pytest.fixture(scope="module")
def ray_instance():
    """One local Ray instance with 2 CPUs for the module (starting one takes seconds); engines reuse it."""
    import logging
    import os

    import ray

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no usage report from CI
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=100 * 1024**2, logging_level=logging.WARNING)
    yield ray
    ray.shutdown()


@needs_ray
@pytest.mark.slow  # starts Ray workers: over 30 s each on a 2-core CPU
@pytest.mark.parametrize("workers", [1, 2])
def test_ray_gives_the_sequential_lines(ray_instance, items, sequential, workers, tmp_path):
    from m23d.scale import RayEngine

    out = tmp_path / "r.jsonl"
    with RayEngine(SPEC, workers=workers) as engine:
        summary = register_batch(items, out, engine, progress=False)
        stats = summary.worker_stats
    assert (summary.done, summary.failed, summary.workers) == (4, 1, workers)
    assert len(stats) == workers and sum(s["pairs"] for s in stats) == 4 and all(s["threads"] == 1 for s in stats)
    assert len({s["pid"] for s in stats}) == workers and all(s["peak_rss_bytes"] > 50e6 for s in stats)
    if workers == 2 and stats[0]["cores"] is not None:  # each worker pinned to its own share of the cores
        assert not set(stats[0]["cores"]) & set(stats[1]["cores"])
    got = _lines(out)
    assert set(got) == set(IDS) and all(_same(got[i], sequential[i]) for i in IDS)
    assert ray_instance.is_initialized()  # an instance the engine did not start is left running


@needs_ray
@pytest.mark.slow  # starts Ray workers: over 30 s each on a 2-core CPU
def test_a_worker_that_exits_mid_run_loses_only_its_pair(ray_instance, items, sequential, tmp_path):
    from m23d.scale import RayEngine

    out = tmp_path / "r.jsonl"
    with RayEngine(SPEC, workers=2, exit_on_ids=["s1"]) as engine:
        summary = register_batch(items, out, engine, progress=False)
        assert engine.replaced == 2  # the worker of s1 died, s1 was retried on a fresh one, which died too
    got = _lines(out)
    assert sorted(got) == sorted(IDS) and (summary.done, summary.failed) == (4, 2)
    assert got["s1"]["error"].startswith("WorkerLost:") and got["s1"]["success"] is False
    assert all(_same(got[i], sequential[i]) for i in ("s0", "s2", "broken"))


@needs_ray
@pytest.mark.slow  # starts Ray workers: over 30 s each on a 2-core CPU
def test_batch_eval_on_ray_equals_the_sequential_eval_to_the_bit(ray_instance, split, sequential_report):
    from m23d.scale import RayEngine

    with RayEngine(SPEC, workers=2) as engine:
        report = evaluate_batch(split, engine, progress=False)
    assert _report_bits(report) == _report_bits(sequential_report)
    assert report.model == sequential_report.model
    assert all(p.seconds > 0 for p in report.pairs[:3])  # the workers' registration times


@needs_ray
@pytest.mark.slow  # starts Ray workers: over 30 s each on a 2-core CPU
def test_cli_eval_with_workers_prints_the_sequential_table(ray_instance, split):
    args = ["eval", str(split), "--limit", "2", "--threads", "1", "--quiet"]
    seq = _runner().invoke(app, args)
    par = _runner().invoke(app, [*args, "--workers", "2"])
    assert seq.exit_code == 0 and par.exit_code == 0, (seq.output, par.output)
    assert par.stdout == seq.stdout and "Registration Recall" in seq.stdout


def test_items_are_plain_data():
    it = BatchItem(id="x", image="a.png", cloud="b.ply", intrinsics="K.txt")
    import pickle

    assert pickle.loads(pickle.dumps(it)) == it and pickle.loads(pickle.dumps(SPEC)) == SPEC
