"""End to end: train `tiny` on a toy split with every mask strategy, save, resume, export; bad input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from m23d.train import MASK_STRATEGIES, TrainConfig, train
from m23d.train.toy_data import write_box_room_split
from m23d_infer.config import get_config
from m23d_infer.dataset import write_metadata
from m23d_infer.errors import ConfigError, DataError, TrainingError

FAST = dict(points_cap=1500, rl_warmup_epochs=0, imae_start_epoch=0, progress=False, num_threads=1, seed=3)


@pytest.fixture(autouse=True)
def _one_thread():
    """The CPU is shared: one torch thread is much faster than two fighting ones."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return write_box_room_split(tmp_path_factory.mktemp("toy"), num_train=2, num_val=1, num_points=1500, seed=0)


def _tensors_equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _onnx_initializers(onnx_path, matcher) -> tuple[int, int, list]:
    """(total elements, elements of the initializers that are matcher parameters, the other initializers).

    Matching is by sorted content, so reshaped/transposed copies of a weight count as that weight.
    Every matcher parameter must be found. The "other" initializers are constants the exporter
    folded from buffers (e.g. the kernel points) and from the graph; they cannot change with training.
    """
    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(onnx_path))
    key = lambda a: (str(a.dtype), np.sort(np.asarray(a).ravel()).tobytes())  # noqa: E731
    params = {key(p.detach().cpu().numpy()) for p in matcher.parameters()}
    total, in_params, others = 0, 0, []
    found = set()
    for init in model.graph.initializer:
        k = key(numpy_helper.to_array(init))
        total += int(np.prod(init.dims))
        if k in params:
            in_params += int(np.prod(init.dims))
            found.add(k)
        else:
            others.append(k)
    missing = [n for n, p in matcher.named_parameters() if key(p.detach().cpu().numpy()) not in found]
    assert not missing, f"parameters missing from the exported graph: {missing[:5]}"
    return total, in_params, sorted(others)


@pytest.mark.slow
def test_every_strategy_trains_saves_and_exports_without_aux(toy, tmp_path):
    from m23d.export import export_checkpoint
    from m23d.models import build_matcher, load_checkpoint

    cfg = get_config("tiny")
    fresh = build_matcher(cfg)
    exported = {}
    for strategy in MASK_STRATEGIES:
        out = tmp_path / strategy
        res = train(toy, out, config="tiny", train_cfg=TrainConfig(epochs=1, mask_strategy=strategy, **FAST))
        assert res.step == 2 and res.epoch == 1 and (out / "last.pt").is_file()
        rows = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
        assert [r["step"] for r in rows] == [1, 2]
        for term in ("loss", "L_d", "L_coarse", "L_fine", "L_pmae", "L_imae", "L_t"):
            assert all(math.isfinite(r[term]) for r in rows)
        if strategy == "none":
            assert all(r["L_pmae"] == 0 and r["L_imae"] == 0 for r in rows)
        else:
            assert all(r["L_pmae"] > 0 and r["L_imae"] > 0 for r in rows)
        val = json.loads((out / "val_log.jsonl").read_text().splitlines()[-1])
        assert {"IR", "FMR", "RR"} <= set(val) and val["epoch"] == 1

        ckpt = load_checkpoint(out / "last.pt")
        aux = ckpt.train_state["aux_model"]
        assert (len(aux) == 0) == (strategy == "none")
        assert ("policy.image.mlp.0.weight" in aux) == (strategy in ("rl", "srlm"))
        state = ckpt.matcher.state_dict()
        assert state.keys() == fresh.state_dict().keys()  # the inference network only
        for name, buf in fresh.named_buffers():  # kernel points travel with the weights, untouched
            if name in state:
                assert torch.equal(state[name], buf), name
        onnx_path = tmp_path / f"{strategy}.onnx"
        export_checkpoint(out / "last.pt", onnx_path, verify=False)
        total, in_params, others = _onnx_initializers(onnx_path, ckpt.matcher)
        # every weight exactly once (the exporter keeps one copy of identical tensors), nothing else
        unique = {
            (str(p.dtype), tuple(p.shape), p.detach().numpy().tobytes()): p.numel() for p in ckpt.matcher.parameters()
        }
        assert in_params == sum(unique.values())
        aux_keys = {
            np.sort(v.numpy().ravel()).tobytes() for v in aux.values() if v.numel() > 1 and v.unique().numel() > 1
        }
        assert not aux_keys & {k[1] for k in others}
        exported[strategy] = (total - in_params, others)
        if strategy == "none":  # provenance: training data, steps, date, the validation the checkpoint saw
            from m23d_infer.graph import read_model_info

            prov = read_model_info(onnx_path).provenance
            assert prov["steps"] == 2 and prov["train_pairs"] == 2 and prov["saved_at"].startswith("20")
            assert prov["validation"] == val and prov["mask_strategy"] == "none"
            assert read_model_info(onnx_path).metadata["m23d_training_data"].endswith("train.pkl")
    # whatever strategy trained it, the graph holds the same non-weight constants (folded from the
    # buffers: kernel points, ...), a few hundred elements at most
    reference = exported["none"]
    assert all(v == reference for v in exported.values())
    assert 0 < reference[0] <= 2 * sum(b.numel() for b in fresh.buffers()) + 64


def test_resume_equals_an_uninterrupted_run(toy, tmp_path):
    from m23d.models import load_checkpoint

    cfg = TrainConfig(epochs=2, mask_strategy="srlm", checkpoint_every=1, **FAST)
    full = train(toy, tmp_path / "full", config="tiny", train_cfg=cfg.replace(max_steps=3))
    part = train(toy, tmp_path / "part", config="tiny", train_cfg=cfg.replace(max_steps=2))
    assert part.step == 2
    resumed = train(toy, tmp_path / "part", config="tiny", train_cfg=cfg.replace(max_steps=3), resume=tmp_path / "part")
    assert resumed.step == full.step == 3 and resumed.epoch == full.epoch == 1
    a, b = load_checkpoint(full.checkpoint), load_checkpoint(resumed.checkpoint)
    assert _tensors_equal(a.matcher.state_dict(), b.matcher.state_dict())
    assert _tensors_equal(a.train_state["aux_model"], b.train_state["aux_model"])
    assert a.train_state["reward_baseline"] == b.train_state["reward_baseline"]
    assert a.train_state["scheduler"] == b.train_state["scheduler"]
    sa, sb = a.train_state["optimizer"]["state"], b.train_state["optimizer"]["state"]
    assert sa.keys() == sb.keys() and all(_tensors_equal(sa[k], sb[k]) for k in sa)
    la = (tmp_path / "full" / "train_log.jsonl").read_text().splitlines()
    lb = (tmp_path / "part" / "train_log.jsonl").read_text().splitlines()
    strip = lambda rows: [{k: v for k, v in json.loads(r).items() if k != "seconds"} for r in rows]  # noqa: E731
    assert strip(la) == strip(lb)
    assert a.neighbor_limits == b.neighbor_limits and a.provenance["steps"] == 3


def test_a_run_saved_with_an_unfused_optimiser_resumes_fused(toy, tmp_path):
    import torch

    cfg = TrainConfig(epochs=1, mask_strategy="none", **FAST)
    part = train(toy, tmp_path / "run", config="tiny", train_cfg=cfg.replace(max_steps=1))
    data = torch.load(part.checkpoint, weights_only=False)
    for group in data["train_state"]["optimizer"]["param_groups"]:  # as saved before the optimiser was fused
        group["fused"] = None
    torch.save(data, part.checkpoint)
    resumed = train(toy, tmp_path / "run", config="tiny", train_cfg=cfg.replace(max_steps=2), resume=tmp_path / "run")
    groups = torch.load(resumed.checkpoint, weights_only=False)["train_state"]["optimizer"]["param_groups"]
    assert resumed.step == 2 and all(g["fused"] is True for g in groups)


def test_a_non_finite_gradient_stops_the_run(toy, tmp_path, monkeypatch):
    from m23d.train import trainer

    real = trainer.build_matcher

    def poisoned(cfg, **kw):  # finite losses, one NaN gradient
        matcher = real(cfg, **kw)
        next(matcher.parameters()).register_hook(lambda g: g * float("nan"))
        return matcher

    monkeypatch.setattr(trainer, "build_matcher", poisoned)
    with pytest.raises(TrainingError, match="a gradient became NaN/Inf at step 0"):
        train(toy, tmp_path / "run", config="tiny", train_cfg=TrainConfig(epochs=1, mask_strategy="none", **FAST))


def test_bad_input_is_refused_before_training(toy, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    write_metadata(empty / "train.pkl", [])
    with pytest.raises(DataError, match="no pairs"):
        train(empty, tmp_path / "r0", config="tiny", train_cfg=TrainConfig(**FAST))
    with pytest.raises(DataError, match="no train.pkl"):
        train(tmp_path, tmp_path / "r1", config="tiny", train_cfg=TrainConfig(**FAST))
    with pytest.raises(ConfigError, match="unknown config"):
        train(toy, tmp_path / "r2", config="huge", train_cfg=TrainConfig(**FAST))
    with pytest.raises(ConfigError, match="mask strategy"):
        TrainConfig(mask_strategy="magic")
    base = TrainConfig(max_steps=1, mask_strategy="random", **FAST)
    train(toy, tmp_path / "r3", config="tiny", train_cfg=base)
    with pytest.raises(ConfigError, match="config 'tiny', which differs from the requested 'small' in image"):
        train(toy, tmp_path / "r3", config="small", train_cfg=base, resume=tmp_path / "r3")
    with pytest.raises(ConfigError, match="mask_strategy='random'"):
        train(toy, tmp_path / "r3", config="tiny", train_cfg=base.replace(mask_strategy="srlm"), resume=tmp_path / "r3")
    assert not (tmp_path / "r0").exists() and not (tmp_path / "r2").exists()


def test_nan_loss_stops_with_step_and_term_after_saving(toy, tmp_path, monkeypatch):
    from m23d.models import load_checkpoint
    from m23d.train import wrapper

    real = wrapper.fine_matching_loss
    calls = {"n": 0}

    def flaky(*args, **kwargs):
        calls["n"] += 1
        loss = real(*args, **kwargs)
        return loss * float("nan") if calls["n"] == 2 else loss

    monkeypatch.setattr(wrapper, "fine_matching_loss", flaky)
    cfg = TrainConfig(epochs=3, mask_strategy="none", **FAST)
    with pytest.raises(TrainingError, match=r"'L_fine'.*step 1") as err:
        train(toy, tmp_path / "nan", config="tiny", train_cfg=cfg)
    assert "last good state" in str(err.value)
    ckpt = load_checkpoint(tmp_path / "nan" / "last.pt")
    assert ckpt.train_state["step"] == 1
    assert all(torch.isfinite(v).all() for v in ckpt.matcher.state_dict().values())


def test_table_iv_switches_build_the_right_modules():
    from m23d.models import build_matcher
    from m23d.train.wrapper import M23DTrainModel

    cfg = get_config("tiny")

    def aux(**kw):
        return set(M23DTrainModel(build_matcher(cfg), cfg, TrainConfig(**kw)).aux)

    assert aux() == {"point_mae", "image_mae", "policy"}
    assert aux(image_mae=False) == {"point_mae", "policy"}  # Table IV F2
    assert aux(point_mae=False) == {"image_mae", "policy"}  # F1
    assert aux(mask_strategy="similarity") == {"point_mae", "image_mae"}
    assert aux(mask_strategy="none") == set()  # BL / Table V M1
    m = M23DTrainModel(build_matcher(cfg), cfg, TrainConfig(cross_modal=False))
    assert m.aux["image_mae"].cross is None  # F3


@pytest.mark.slow
def test_mae_losses_fall_when_overfitting_one_pair(toy):
    from m23d.models import build_matcher
    from m23d.train.dataset import PairDataset, find_split
    from m23d.train.wrapper import M23DTrainModel, StepContext

    cfg = get_config("tiny")
    tc = TrainConfig(mask_strategy="similarity", **FAST)
    ds = PairDataset(find_split(toy, "train"), cfg, tc, neighbor_limits=(4, 10, 26, 40), augment=False)
    sample = ds.load(0)
    torch.manual_seed(0)
    model = M23DTrainModel(build_matcher(cfg), cfg, tc)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    hist = []
    for step in range(30):
        out = model(sample, StepContext(0, step, torch.Generator().manual_seed(0)))
        opt.zero_grad()
        out.loss.backward()
        opt.step()
        hist.append((out.terms["L_pmae"].item(), out.terms["L_imae"].item(), out.terms["L_d"].item()))
    h = np.array(hist)
    first, last = h[:3].mean(0), h[-3:].mean(0)
    assert last[0] < 0.7 * first[0], h[:, 0]
    assert last[1] < 0.7 * first[1], h[:, 1]
    assert last[2] < first[2]


def test_cli_train_and_one_line_error(toy, tmp_path):
    from typer.testing import CliRunner

    from m23d.cli.app import app

    runner = CliRunner()
    args = [
        "train",
        "--config",
        "tiny",
        "--data",
        str(toy),
        "--out",
        str(tmp_path / "cli"),
        "--max-steps",
        "1",
        "--no-progress",
        "--threads",
        "1",
        "--mask-strategy",
        "random",
        "--set",
        "points_cap=1500",
    ]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["steps"] == 1
    res = runner.invoke(app, args + ["--resume", str(tmp_path / "cli"), "--max-steps", "2"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["steps"] == 2
    bad = runner.invoke(
        app, ["train", "--config", "nope", "--data", str(toy), "--out", str(tmp_path / "x"), "--no-progress"]
    )
    assert bad.exit_code == 2  # a closed choice: the usage error names the value and lists the presets
    assert "'nope' is not one of" in bad.output and "'lite'" in bad.output


def test_ctrl_c_stops_after_the_step_saves_and_resumes(toy, tmp_path, monkeypatch):
    import signal

    from m23d.models import load_checkpoint
    from m23d.train import wrapper

    real = wrapper.fine_matching_loss
    calls = {"n": 0}

    def interrupting(*args, **kwargs):  # Ctrl-C arrives in the middle of the 2nd step
        calls["n"] += 1
        if calls["n"] == 2:
            signal.raise_signal(signal.SIGINT)
        return real(*args, **kwargs)

    monkeypatch.setattr(wrapper, "fine_matching_loss", interrupting)
    cfg = TrainConfig(epochs=2, mask_strategy="none", max_steps=4, **FAST)
    before = signal.getsignal(signal.SIGINT)  # Python's default, or SIG_IGN when the suite runs as a background job
    res = train(toy, tmp_path / "run", config="tiny", train_cfg=cfg)
    assert res.interrupted and res.step == 2  # the interrupted step completed, no further step started
    assert load_checkpoint(res.checkpoint).train_state["step"] == 2
    assert signal.getsignal(signal.SIGINT) is before  # handler restored
    monkeypatch.setattr(wrapper, "fine_matching_loss", real)
    resumed = train(toy, tmp_path / "run", config="tiny", train_cfg=cfg, resume=tmp_path / "run")
    assert not resumed.interrupted and resumed.step == 4


def test_resume_accepts_changed_matching_thresholds(toy, tmp_path):
    """Inference-time matching settings (e.g. a recalibrated acceptance rule) do not block a resume."""
    import dataclasses

    from m23d_infer.config import tiny_config

    base = TrainConfig(max_steps=1, mask_strategy="none", **FAST)
    train(toy, tmp_path / "run", config="tiny", train_cfg=base)
    cfg = tiny_config()
    cfg = cfg.replace(matching=dataclasses.replace(cfg.matching, min_inliers=cfg.matching.min_inliers + 7))
    res = train(toy, tmp_path / "run", config=cfg, train_cfg=base.replace(max_steps=2), resume=tmp_path / "run")
    assert res.step == 2
    from m23d.models import load_checkpoint

    # ... and they are what the new checkpoint holds (an exported model carries the rule of its config)
    assert load_checkpoint(res.checkpoint).config.matching == cfg.matching
    tuned = train(toy, tmp_path / "tuned", config=cfg, train_cfg=base, init_from=tmp_path / "run")
    assert load_checkpoint(tuned.checkpoint).config == cfg


def test_gt_radii_follow_the_matcher_config():
    """Unset GT radii come from the voxel size (m) and the fine-map stride (px); `small` keeps its published values."""
    small = TrainConfig().resolve(get_config("small"))
    assert (small.gt_radius_3d, small.gt_radius_2d) == pytest.approx((0.0375, 8.0))
    assert (small.fine_negative_radius_3d, small.fine_negative_radius_2d) == pytest.approx((0.10, 12.0))
    lite = TrainConfig().resolve(get_config("lite"))
    assert (lite.gt_radius_3d, lite.gt_radius_2d) == pytest.approx((0.075, 4.0))
    assert (lite.fine_negative_radius_3d, lite.fine_negative_radius_2d) == pytest.approx((0.20, 6.0))
    assert lite.resolve(get_config("small")) == lite  # resolved values are kept (idempotent)
    explicit = TrainConfig(gt_radius_2d=5.0).resolve(get_config("lite"))
    assert explicit.gt_radius_2d == 5.0 and explicit.gt_radius_3d == pytest.approx(0.075)


def test_checkpoint_stores_the_resolved_radii_and_resume_accepts_an_unresolved_request(toy, tmp_path):
    from m23d_infer.config import tiny_config

    base = TrainConfig(max_steps=1, mask_strategy="none", **FAST)
    train(toy, tmp_path / "run", config="tiny", train_cfg=base)
    saved = json.loads((tmp_path / "run" / "train_config.json").read_text())["train"]
    assert saved["gt_radius_3d"] == pytest.approx(1.5 * tiny_config().points.voxel_size)
    res = train(toy, tmp_path / "run", config="tiny", train_cfg=base.replace(max_steps=2), resume=tmp_path / "run")
    assert res.step == 2


def test_loader_workers_give_the_same_run(toy, tmp_path):
    """Pairs prepared in worker processes (--workers) train exactly as pairs loaded in the loop."""
    logs = {}
    for workers in (0, 1):
        cfg = TrainConfig(epochs=2, mask_strategy="none", num_workers=workers, **FAST)
        train(toy, tmp_path / f"w{workers}", config="tiny", train_cfg=cfg)
        logs[workers] = [
            {k: v for k, v in json.loads(line).items() if k != "seconds"}
            for line in (tmp_path / f"w{workers}" / "train_log.jsonl").read_text().splitlines()
        ]
    assert len(logs[0]) == 4 and logs[0] == logs[1]
    with pytest.raises(ConfigError):
        TrainConfig(num_workers=-1)


def test_every_epoch_draws_its_own_pairs(toy, tmp_path):
    """With --epoch-pairs, epoch e trains on the first pairs of its own permutation (not epoch 0's again)."""
    from m23d.train.trainer import _epoch_order

    cfg = TrainConfig(epochs=6, epoch_pairs=1, mask_strategy="none", **FAST)
    train(toy, tmp_path / "run", config="tiny", train_cfg=cfg)
    rows = [json.loads(line) for line in (tmp_path / "run" / "train_log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == list(range(6))
    expected = [int(_epoch_order(cfg.seed, e, 2)[0]) for e in range(6)]
    assert [r["pair"] for r in rows] == expected and len(set(expected)) == 2


def test_init_from_starts_a_new_run_from_the_weights(toy, tmp_path, monkeypatch):
    """Fine-tuning: the new run starts at step 0 from the checkpoint's matcher and MAE/RL weights,
    with a fresh optimiser and its own settings, and records where it started."""
    from m23d.models import load_checkpoint

    cfg = TrainConfig(epochs=1, mask_strategy="srlm", **FAST)
    first = train(toy, tmp_path / "a", config="tiny", train_cfg=cfg.replace(max_steps=2))
    a = load_checkpoint(first.checkpoint)
    tuned_cfg = cfg.replace(max_steps=1, lr=3e-5, lr_decay=0.99)
    with monkeypatch.context() as m:  # a step that updates nothing: the saved weights must be the init's
        m.setattr(torch.optim.Adam, "step", lambda self, closure=None: None)
        tuned = train(toy, tmp_path / "b", config="tiny", train_cfg=tuned_cfg, init_from=tmp_path / "a")
    b = load_checkpoint(tuned.checkpoint)
    assert tuned.step == 1
    assert _tensors_equal(a.matcher.state_dict(), b.matcher.state_dict())
    assert _tensors_equal(a.train_state["aux_model"], b.train_state["aux_model"])
    assert b.train_state["optimizer"]["state"] == {}  # fresh: nothing carried over from a's optimiser
    assert b.train_state["train_config"]["lr"] == 3e-5
    assert b.neighbor_limits == a.neighbor_limits
    assert b.provenance["init_from"]["step"] == b.provenance["init_from"]["total_steps"] == 2
    assert a.provenance["total_steps"] == 2 and b.provenance["total_steps"] == 3  # 2 behind the init + 1
    assert b.provenance["init_from"]["checkpoint"].endswith("last.pt")
    assert json.loads((tmp_path / "b" / "train_config.json").read_text())["init_from"] == b.provenance["init_from"]
    # a real step changes the weights; a resume of the fine-tuned run keeps its origin
    more = train(toy, tmp_path / "b", config="tiny", train_cfg=tuned_cfg.replace(max_steps=2), resume=tmp_path / "b")
    c = load_checkpoint(more.checkpoint)
    assert more.step == 2 and not _tensors_equal(a.matcher.state_dict(), c.matcher.state_dict())
    assert c.provenance["init_from"] == b.provenance["init_from"]
    # another MAE/RL setup: the matcher is taken, the training heads start fresh
    with monkeypatch.context() as m:
        m.setattr(torch.optim.Adam, "step", lambda self, closure=None: None)
        plain = train(
            toy,
            tmp_path / "c",
            config="tiny",
            init_from=tmp_path / "a",
            train_cfg=cfg.replace(max_steps=1, mask_strategy="none", image_mae=False, point_mae=False),
        )
    assert _tensors_equal(a.matcher.state_dict(), load_checkpoint(plain.checkpoint).matcher.state_dict())


def test_init_from_refuses_another_network_and_resume_together(toy, tmp_path):
    cfg = TrainConfig(epochs=1, max_steps=1, mask_strategy="none", **FAST)
    train(toy, tmp_path / "a", config="tiny", train_cfg=cfg)
    with pytest.raises(ConfigError, match="cannot start from"):
        train(toy, tmp_path / "b", config="small", train_cfg=cfg, init_from=tmp_path / "a")
    with pytest.raises(ConfigError, match="not both"):
        train(toy, tmp_path / "a", config="tiny", train_cfg=cfg, init_from=tmp_path / "a", resume=tmp_path / "a")


def test_lean_copy_drops_only_adams_moments_and_resumes(toy, tmp_path, capsys):
    """`python -m m23d.train.carry`: the carried file is last.pt without the optimiser's per-parameter state;
    a run resumes from it; a missing file or one without a training state is a one-line error (exit 2)."""
    from m23d.models import load_checkpoint, save_checkpoint
    from m23d.train.carry import main as carry_main
    from m23d.train.carry import write_lean_copy

    cfg = TrainConfig(epochs=2, mask_strategy="srlm", **FAST)
    run = train(toy, tmp_path / "run", config="tiny", train_cfg=cfg.replace(max_steps=2))
    lean_path = tmp_path / "carried" / "lean.pt"
    assert write_lean_copy(run.checkpoint, lean_path) == 2
    full, lean = load_checkpoint(run.checkpoint), load_checkpoint(lean_path)
    assert full.train_state["optimizer"]["state"] and lean.train_state["optimizer"]["state"] == {}
    assert lean.train_state["optimizer"]["param_groups"] == full.train_state["optimizer"]["param_groups"]
    assert _tensors_equal(full.matcher.state_dict(), lean.matcher.state_dict())
    assert _tensors_equal(full.train_state["aux_model"], lean.train_state["aux_model"])
    same = ("step", "epoch", "scheduler", "train_config", "reward_baseline")
    assert all(lean.train_state[k] == full.train_state[k] for k in same)
    as_text = lambda d: json.dumps(d, sort_keys=True)  # noqa: E731  (val metrics may be NaN: NaN != NaN)
    assert as_text(lean.provenance) == as_text(full.provenance) and lean.neighbor_limits == full.neighbor_limits
    assert lean_path.stat().st_size < run.checkpoint.stat().st_size

    resumed = train(toy, tmp_path / "resumed", config="tiny", train_cfg=cfg.replace(max_steps=3), resume=lean_path)
    assert resumed.step == 3 and load_checkpoint(resumed.checkpoint).train_state["optimizer"]["state"]

    assert carry_main([str(tmp_path / "missing.pt"), str(tmp_path / "x.pt")]) == 2
    save_checkpoint(tmp_path / "weights.pt", full.matcher, full.neighbor_limits, full.provenance)
    with pytest.raises(TrainingError, match="no training state"):
        write_lean_copy(tmp_path / "weights.pt", tmp_path / "x.pt")
    assert carry_main([str(tmp_path / "weights.pt"), str(tmp_path / "x.pt")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("error: ") for line in err)
    assert not (tmp_path / "x.pt").exists()


def test_a_frozen_image_backbone_keeps_its_weights_and_the_rest_trains(toy, tmp_path):
    from m23d.models import load_checkpoint

    cfg = TrainConfig(epochs=2, mask_strategy="none", freeze_image_backbone=True, checkpoint_every=1, **FAST)
    train(toy, tmp_path / "run", config="tiny", train_cfg=cfg.replace(max_steps=1))
    first = load_checkpoint(tmp_path / "run" / "last.pt").matcher.state_dict()
    train(toy, tmp_path / "run", config="tiny", train_cfg=cfg.replace(max_steps=3), resume=tmp_path / "run")
    later = load_checkpoint(tmp_path / "run" / "last.pt").matcher.state_dict()
    image = [k for k in first if k.startswith("image_backbone.")]
    rest = [k for k in first if not k.startswith("image_backbone.") and first[k].is_floating_point()]
    assert image and all(torch.equal(first[k], later[k]) for k in image)
    assert any(not torch.equal(first[k], later[k]) for k in rest)
