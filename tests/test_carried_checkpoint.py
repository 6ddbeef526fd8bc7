"""The training state carried between sessions (checkpoints/README.md): it must resume, and its committed
log must reach exactly the step it holds, so that the next session continues the run and loses nothing."""

import gzip
import json
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from m23d.models import load_checkpoint
from m23d.train.config import TrainConfig
from m23d.train.trainer import (
    TRAIN_STATE_VERSION,
    _check_same_network,
    make_optimizer,
    make_scheduler,
    restore_training_state,
)
from m23d.train.wrapper import M23DTrainModel
from m23d_infer.config import get_config

ROOT = Path(__file__).resolve().parents[1]
#: the carried runs: the current one (lite-m23d-720) and the one whose weights it started from (lite-m23d-600)
RUNS = ("lite-m23d-600", "lite-m23d-720")


def _carried_path(run: str) -> Path:
    return ROOT / "checkpoints" / f"{run}-last.pt"


@pytest.fixture(
    scope="module",
    params=[r for r in RUNS if _carried_path(r).is_file()]
    or [pytest.param(None, marks=pytest.mark.skip(reason="no training state is carried"))],
)
def run(request):
    return request.param


@pytest.fixture(scope="module")
def carried(run):
    return load_checkpoint(_carried_path(run))


def test_carried_state_resumes_into_a_fresh_lite_model(carried):
    ts = carried.train_state
    assert ts["version"] == TRAIN_STATE_VERSION
    cfg = get_config("lite")
    _check_same_network(carried, cfg, "resume")  # what `m23d train --config lite --resume` checks first
    tcfg = TrainConfig.from_dict(ts["train_config"])
    model = M23DTrainModel(carried.matcher, cfg, tcfg)
    opt = make_optimizer(model, tcfg)
    sched = make_scheduler(opt, tcfg)
    prog = restore_training_state(carried, model, opt, sched)
    assert prog.step == ts["step"] > 0
    # the lean copy carries no Adam moments (they start again); the lr is the schedule's after the completed epochs
    assert len(opt.state) == 0
    assert sched.last_epoch == prog.epoch
    assert opt.param_groups[0]["lr"] == pytest.approx(tcfg.lr * tcfg.lr_decay**prog.epoch)
    assert carried.provenance["steps"] == prog.step


def test_committed_records_reach_the_carried_step(run, carried):
    step = carried.train_state["step"]
    records = ROOT / "docs" / "training" / run
    with gzip.open(records / "train_log.jsonl.gz", "rt") as f:
        steps = [json.loads(line)["step"] for line in f]
    assert steps == list(range(1, step + 1)), "the committed train log must hold steps 1..N of the carried state"
    config = json.loads((records / "train_config.json").read_text())
    assert config["train"] == carried.train_state["train_config"]


def test_carried_file_stays_small(run):
    path = _carried_path(run)
    assert path.stat().st_size < 25e6, "carry the lean copy: python -m m23d.train.carry RUN/last.pt " + str(path)
