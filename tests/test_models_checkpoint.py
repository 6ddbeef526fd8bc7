"""Checkpoint round trip and the errors of load_checkpoint."""

from fractions import Fraction

import pytest
import torch

from m23d.models import CHECKPOINT_FORMAT, build_matcher, load_checkpoint, save_checkpoint
from m23d.models.complexity import count_parameters
from m23d_infer.config import FORMAT_VERSION, small_config, tiny_config
from m23d_infer.errors import ConfigError, InputFileError, ModelFormatError

LIMITS = (20, 26, 29, 33)


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    torch.manual_seed(0)
    m = build_matcher(tiny_config())
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    save_checkpoint(path, m, LIMITS, {"training_data": "unit test"}, {"step": 3, "aux_model": {"w": torch.ones(2)}})
    return path, m


def test_round_trip(saved):
    path, m = saved
    ck = load_checkpoint(path)
    assert ck.config == tiny_config()
    assert ck.neighbor_limits == LIMITS
    assert ck.provenance == {"training_data": "unit test"}
    assert ck.train_state["step"] == 3 and torch.equal(ck.train_state["aux_model"]["w"], torch.ones(2))
    assert not ck.matcher.training
    a, b = m.state_dict(), ck.matcher.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert any(k.endswith("kernel_points") for k in b)


def _write(path, obj):
    torch.save(obj, path)
    return path


def _good(saved):
    return torch.load(saved[0], weights_only=True)


def test_missing_file(tmp_path):
    with pytest.raises(InputFileError, match="does not exist"):
        load_checkpoint(tmp_path / "none.pt")


def test_not_a_torch_file(tmp_path):
    p = tmp_path / "junk.pt"
    p.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ModelFormatError, match="not a readable torch checkpoint|could not be read") as info:
        load_checkpoint(p)
    message = str(info.value)  # one line naming what failed, not torch's paragraphs nor the trust hint
    assert "\n" not in message and "weights_only" not in message and "Check the documentation" not in message


def test_not_a_dict(tmp_path):
    with pytest.raises(ModelFormatError, match="holds a list"):
        load_checkpoint(_write(tmp_path / "l.pt", [1, 2]))


def test_wrong_format(tmp_path, saved):
    d = _good(saved)
    d["format"] = "something-else"
    with pytest.raises(ModelFormatError, match="not an m23d checkpoint"):
        load_checkpoint(_write(tmp_path / "f.pt", d))
    with pytest.raises(ModelFormatError, match="not an m23d checkpoint"):
        load_checkpoint(_write(tmp_path / "sd.pt", d["model"]))  # a bare state_dict


def test_unknown_version(tmp_path, saved):
    d = _good(saved)
    d["format_version"] = FORMAT_VERSION + 1
    with pytest.raises(ModelFormatError, match="format version"):
        load_checkpoint(_write(tmp_path / "v.pt", d))


def test_invalid_config(tmp_path, saved):
    d = _good(saved)
    d["config"] = {**d["config"], "bogus": 1}
    with pytest.raises(ConfigError, match="bogus"):
        load_checkpoint(_write(tmp_path / "c.pt", d))


def test_state_dict_mismatch(tmp_path, saved):
    d = _good(saved)
    d["config"] = small_config().to_dict()  # tiny weights, small network
    with pytest.raises(ConfigError, match="do not match the network"):
        load_checkpoint(_write(tmp_path / "m.pt", d))
    d = _good(saved)
    d["model"] = {k: v for k, v in d["model"].items() if "transformer" not in k}
    with pytest.raises(ConfigError, match="missing"):
        load_checkpoint(_write(tmp_path / "m2.pt", d))


def test_bad_neighbor_limits(tmp_path, saved):
    d = _good(saved)
    d["neighbor_limits"] = [10, 10]
    with pytest.raises(ModelFormatError, match="neighbor_limits"):
        load_checkpoint(_write(tmp_path / "n.pt", d))
    with pytest.raises(ModelFormatError, match="neighbor_limits"):
        save_checkpoint(tmp_path / "x.pt", saved[1], [0, 1, 2, 3])


def test_untrusted_objects_need_opt_in(tmp_path, saved):
    d = _good(saved)
    d["train_state"] = {"thing": Fraction(1, 3)}  # not a tensor/plain value: refused in weights_only mode
    p = tmp_path / "o.pt"
    torch.save(d, p)
    with pytest.raises(ModelFormatError, match="weights_only=False"):
        load_checkpoint(p)
    assert load_checkpoint(p, weights_only=False).train_state["thing"] == Fraction(1, 3)


def test_format_constant():
    assert CHECKPOINT_FORMAT == "m23d-checkpoint"
    assert count_parameters(build_matcher(tiny_config())) > 0
