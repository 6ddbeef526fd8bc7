"""Evaluation protocols: ``evaluate(..., protocol=EvalProtocol("near"|"any"|"prior"))`` and
``m23d eval --protocol``. The draws are seeded per pair, ``near`` is the old path exactly, ``any`` keeps the
frame-independent metrics of a frame-aware registrar, ``prior`` hands the registrar a prior of the asked size,
and the Ray/batch path (``evaluate_batch``) applies the same transforms in its workers."""

from __future__ import annotations

import json
from dataclasses import asdict

import numpy as np
import pytest
from stubs import StubRegistration
from typer.testing import CliRunner

from m23d.cli.app import app
from m23d.data.benchmark import BenchmarkRecipe, build_benchmark
from m23d_infer.dataset import load_pair, metadata_root, read_metadata
from m23d_infer.errors import ConfigError
from m23d_infer.evaluate import evaluate
from m23d_infer.metrics import backproject_pixels
from m23d_infer.prior import axis_angle_matrix, pose_difference, rotation_angle_deg, to_frame
from m23d_infer.protocols import PROTOCOLS, EvalProtocol, invert, perturb_pose, random_rigid_transform


def _kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rigid G with b = G a (rows matched)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    ca, cb = a.mean(0), b.mean(0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    G = np.eye(4)
    G[:3, :3] = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    G[:3, 3] = cb - G[:3, :3] @ ca
    return G


class Oracle:
    """A frame-aware stub: recovers the transform of the cloud it is given (Kabsch against the stored cloud) and
    returns ground-truth correspondences and ``T_gt @ delta`` in that frame, or the prior it is given
    (``use_prior``). Pairs in metadata order; ``calls`` records (cloud, keyword arguments)."""

    def __init__(self, pkl, delta=np.eye(4), use_prior=False):
        root = metadata_root(pkl)
        self.pairs = [load_pair(e, root) for e in read_metadata(pkl)]
        self.delta, self.use_prior, self.calls = delta, use_prior, []

    def register(self, image, cloud, K, depth=None, **kw):
        p = self.pairs[len(self.calls)]
        self.calls.append((np.array(cloud), kw))
        G = _kabsch(p.cloud, cloud)
        v, u = np.nonzero(p.depth > 0)
        v, u = v[::7], u[::7]
        pix = np.stack([u, v], 1).astype(float)
        X = backproject_pixels(pix, p.depth[v, u], K)
        T = p.T_cam_from_cloud
        pts = to_frame(G, (X - T[:3, 3]) @ T[:3, :3])
        T_est = np.asarray(kw["T_init"]) if self.use_prior else T @ self.delta @ invert(G)
        return StubRegistration(T_est, pix, pts)


class Recorder:
    """Records exactly what it is called with and answers the stored ground truth (no arithmetic on the inputs)."""

    def __init__(self, pkl):
        root = metadata_root(pkl)
        self.pairs = [load_pair(e, root) for e in read_metadata(pkl)]
        self.calls = []

    def register(self, image, cloud, K, depth=None):  # no T_init: near and any must not pass one
        p = self.pairs[len(self.calls)]
        self.calls.append((image, cloud, K, depth))
        v, u = np.nonzero(p.depth > 0)
        n = min(len(u[::5]), len(cloud))
        pix = np.stack([u, v], 1)[::5][:n].astype(float)
        return StubRegistration(p.T_cam_from_cloud @ _delta(), pix, np.asarray(cloud)[:n])


def _delta(deg=0.5, t=(0.02, 0.0, 0.0)):
    d = np.eye(4)
    d[:3, :3] = axis_angle_matrix(np.array([1.0, 0.0, 0.0]), deg)
    d[:3, 3] = t
    return d


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    out = tmp_path_factory.mktemp("protocols")
    recipe = BenchmarkRecipe(name="eval-protocols", scenes=(0, 0, 2), frames_per_sequence=50, height=24, width=32)
    build_benchmark(out / "b", recipe, progress=False)
    pkl = out / "b" / "metadata" / "test.pkl"
    assert len(read_metadata(pkl)) >= 3
    return pkl


def _strip(report) -> dict:
    d = report.to_dict()
    d.pop("seconds")
    for p in d["pairs"]:
        p.pop("seconds")
    return d


# --------------------------------------------------------------------------- the protocol objects
def test_protocol_settings_are_checked():
    assert PROTOCOLS == ("near", "any", "prior") and EvalProtocol().name == "near"
    for bad in (
        {"name": "far"},
        {"seed": -1},
        {"seed": 1.5},
        {"any_rotation_deg": 181.0},
        {"prior_translation_m": -0.1},
        {"prior_rotation_deg": float("nan")},
        {"any_translation_m": float("inf")},
    ):
        with pytest.raises(ConfigError):
            EvalProtocol(**bad)
    assert EvalProtocol().to_dict() == {"name": "near"}
    assert EvalProtocol("prior", seed=4).to_dict() == {
        "name": "prior",
        "seed": 4,
        "prior_rotation_deg": 15.0,
        "prior_translation_m": 0.5,
    }
    assert set(EvalProtocol("any").to_dict()) == {
        "name",
        "seed",
        "any_rotation_deg",
        "any_translation_m",
        "search",
        "up_known",
    }


def test_the_draws_are_seeded_per_pair_and_of_the_asked_size():
    cloud = np.random.default_rng(0).normal(size=(50, 3))
    T = np.eye(4)
    T[:3, :3] = axis_angle_matrix(np.array([0.2, 1.0, 0.0]), 30.0)
    T[:3, 3] = (0.1, -0.3, 1.2)
    anyp = EvalProtocol("any", seed=7)
    a, b = anyp.apply(cloud, T, "scene|img|cld"), anyp.apply(cloud, T, "scene|img|cld")
    assert np.array_equal(a.cloud, b.cloud) and np.array_equal(a.T_gt, b.T_gt) and a.T_init is None
    assert not np.allclose(a.G, EvalProtocol("any", seed=8).apply(cloud, T, "scene|img|cld").G)
    assert not np.allclose(a.G, anyp.apply(cloud, T, "scene|img|other").G)
    assert np.allclose(to_frame(a.T_gt, a.cloud), to_frame(T, cloud), atol=1e-12)  # the same camera-frame points
    assert np.allclose(a.cloud, to_frame(a.G, cloud), atol=0)
    rng = np.random.default_rng(3)
    for _ in range(200):
        G = random_rigid_transform(rng, 40.0, 1.5)
        assert rotation_angle_deg(G[:3, :3]) <= 40.0 + 1e-9 and np.linalg.norm(G[:3, 3]) <= 1.5
        assert np.allclose(G[:3, :3].T @ G[:3, :3], np.eye(3), atol=1e-12)
    assert np.array_equal(random_rigid_transform(rng, 0.0, 0.0), np.eye(4))
    pri = EvalProtocol("prior", seed=1, prior_rotation_deg=15.0, prior_translation_m=0.5)
    p = pri.apply(cloud, T, "k")
    assert p.cloud is cloud and np.array_equal(p.T_gt, T) and np.array_equal(pri.apply(cloud, T, "k").T_init, p.T_init)
    assert pose_difference(p.T_init, T) == pytest.approx((15.0, 0.5), abs=1e-9)
    assert pose_difference(perturb_pose(T, 0.0, 0.0, rng), T) == pytest.approx((0.0, 0.0), abs=1e-7)
    near = EvalProtocol().apply(cloud, T, "k")
    assert near.cloud is cloud and near.T_gt is T and near.T_init is None


# --------------------------------------------------------------------------- evaluate() under each protocol
def test_near_is_the_old_path_exactly(split):
    old, new = Recorder(split), Recorder(split)
    r_old = evaluate(split, old, progress=False)
    r_new = evaluate(split, new, progress=False, protocol=EvalProtocol("near", seed=5))
    assert len(old.calls) == len(new.calls) == len(read_metadata(split))
    for a, b in zip(old.calls, new.calls):
        assert all(np.array_equal(x, y) for x, y in zip(a[:3], b[:3])) and a[3] is None and b[3] is None
    assert _strip(r_old) == _strip(r_new) and r_new.protocol == {"name": "near"}
    assert r_old.summary_dict()["protocol"] == {"name": "near"}


def test_any_moves_every_cloud_and_keeps_the_frame_independent_metrics(split, tmp_path):
    d = _delta(2.0, (0.03, 0.01, 0.0))
    near = evaluate(split, Oracle(split, d), progress=False)
    stub = Oracle(split, d)
    anyp = EvalProtocol("any", seed=3)
    got = evaluate(split, stub, progress=False, protocol=anyp, out_json=tmp_path / "any.json")
    pairs = stub.pairs
    for (cloud, kw), p in zip(stub.calls, pairs):
        assert kw == {} and cloud.shape == p.cloud.shape
        G = _kabsch(p.cloud, cloud)
        assert rotation_angle_deg(G[:3, :3]) > 1.0  # moved (a 180-degree draw is never this small here)
    for a, b in zip(near.pairs, got.pairs):
        assert a.registered == b.registered and a.feature_matched == b.feature_matched
        assert a.inlier_ratio == pytest.approx(b.inlier_ratio, abs=1e-9)
        assert a.rmse == pytest.approx(b.rmse, abs=1e-6) and a.rre_deg == pytest.approx(b.rre_deg, abs=1e-5)
    assert got.mean.rr == near.mean.rr == 1.0
    written = json.loads((tmp_path / "any.json").read_text())
    assert written["protocol"] == anyp.to_dict()
    # seeded: the same clouds again; every 2nd pair gets the transform it had in the full run
    again = Oracle(split, d)
    evaluate(split, again, progress=False, protocol=anyp)
    assert all(np.array_equal(a[0], b[0]) for a, b in zip(stub.calls, again.calls))
    half = Oracle(split, d)
    half.pairs = pairs[::2]
    evaluate(split, half, progress=False, protocol=anyp, every=2)
    assert all(np.array_equal(a[0], b[0]) for a, b in zip(stub.calls[::2], half.calls))


def test_prior_hands_the_registrar_a_prior_of_the_asked_size(split):
    stub = Oracle(split, use_prior=True)
    proto = EvalProtocol("prior", seed=2, prior_rotation_deg=15.0, prior_translation_m=0.5)
    rep = evaluate(split, stub, progress=False, protocol=proto)
    for (cloud, kw), p in zip(stub.calls, stub.pairs):
        assert np.array_equal(cloud, p.cloud)  # the cloud as stored
        assert pose_difference(kw["T_init"], p.T_cam_from_cloud) == pytest.approx((15.0, 0.5), abs=1e-6)
    assert rep.mean.rr == 0.0 and rep.protocol["prior_rotation_deg"] == 15.0
    exact = evaluate(
        split,
        Oracle(split, use_prior=True),
        progress=False,
        protocol=EvalProtocol("prior", prior_rotation_deg=0.0, prior_translation_m=0.0),
    )
    assert exact.mean.rr == 1.0  # a perfect prior returned as the estimate registers every pair


def test_the_batch_workers_apply_the_same_protocol(split):
    """evaluate_batch: the workers transform the pairs (PairWorker.eval_pair), this process scores them."""
    from m23d_infer.batch import PairWorker, RegistrarSpec, evaluate_batch

    class FakeEngine:
        def __init__(self, worker):
            self.worker = worker

        def start(self):
            pass

        def run(self, method, tasks):
            done = [(i, getattr(self.worker, method)(t)) for i, t in enumerate(tasks)]
            yield from reversed(done)  # out of order: the replay puts them back in split order

        def call(self, method):
            return {}

    for proto, stub_kw in ((EvalProtocol("any", seed=9), {}), (EvalProtocol("prior", seed=9), {"use_prior": True})):
        worker = PairWorker.__new__(PairWorker)
        worker.registrar, worker._k_cache, worker.pairs = Oracle(split, _delta(), **stub_kw), {}, 0
        worker.spec = RegistrarSpec()
        batch = evaluate_batch(split, FakeEngine(worker), progress=False, protocol=proto)
        seq = evaluate(split, Oracle(split, _delta(), **stub_kw), progress=False, protocol=proto)
        for a, b in zip(batch.pairs, seq.pairs):
            a, b = asdict(a), asdict(b)
            for k in ("seconds", "timings"):
                a.pop(k), b.pop(k)
            assert a == b
        assert batch.protocol == seq.protocol == proto.to_dict()


# --------------------------------------------------------------------------- the CLI
def test_cli_eval_protocols(split, tmp_path, monkeypatch):
    import m23d_infer.registrar as registrar_module

    state = {"use_prior": False, "made": None}

    def fake_registrar(model=None, num_threads=None, **kw):
        state["made"] = Oracle(split, use_prior=state["use_prior"])
        return state["made"]

    monkeypatch.setattr(registrar_module, "Registrar", fake_registrar)
    out = tmp_path / "r.json"
    res = CliRunner().invoke(
        app,
        [
            "eval",
            str(split),
            "--protocol",
            "any",
            "--protocol-seed",
            "3",
            "--any-rotation-deg",
            "90",
            "--out",
            str(out),
            "--quiet",
        ],
    )
    assert res.exit_code == 0, res.output
    rep = json.loads(out.read_text())
    assert rep["protocol"] == {
        "name": "any",
        "seed": 3,
        "any_rotation_deg": 90.0,
        "any_translation_m": 2.0,
        "search": False,
        "up_known": False,
    }
    assert rep["mean"]["rr"] == 1.0 and "protocol any" in res.stdout
    assert all(kw == {} for _, kw in state["made"].calls)
    state["use_prior"] = True
    res = CliRunner().invoke(
        app,
        [
            "eval",
            str(split),
            "--protocol",
            "prior",
            "--prior-rotation-deg",
            "0",
            "--prior-translation-m",
            "0",
            "--out",
            str(out),
            "--quiet",
        ],
    )
    assert res.exit_code == 0, res.output
    rep = json.loads(out.read_text())
    assert rep["protocol"]["name"] == "prior" and rep["mean"]["rr"] == 1.0
    assert all("T_init" in kw for _, kw in state["made"].calls)
    res = CliRunner().invoke(app, ["eval", str(split), "--prior-rotation-deg", "5"])
    assert res.exit_code == 2 and "--protocol prior" in res.stderr, res.output
    res = CliRunner().invoke(app, ["eval", str(split), "--protocol", "far"])
    assert res.exit_code == 2 and "near" in res.output, res.output
    res = CliRunner().invoke(app, ["eval", str(split), "--protocol", "prior", "--prior-rotation-deg", "200"])
    assert res.exit_code == 2 and "prior_rotation_deg" in res.stderr, res.output
