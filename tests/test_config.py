import json

import pytest

from m23d_infer.config import MatcherConfig, PRESETS, get_config
from m23d_infer.errors import ConfigError


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_config_round_trips_through_json(name):
    cfg = get_config(name)
    back = MatcherConfig.from_json(cfg.to_json())
    assert back == cfg
    assert json.loads(cfg.to_json())["name"] == name


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_native_size_is_valid(name):
    cfg = get_config(name)
    cfg.check_image_size(*cfg.image_size())
    gh, gw = cfg.token_grid()
    assert gh * cfg.patches.cell_px == cfg.image_height and gw * cfg.patches.cell_px == cfg.image_width


def test_paper_derived_values_match_design():
    cfg = get_config("paper")
    assert cfg.points.voxel_sizes() == pytest.approx((0.025, 0.05, 0.1, 0.2))
    assert cfg.points.radii() == pytest.approx((0.0625, 0.125, 0.25, 0.5))
    assert cfg.points.sigmas() == pytest.approx((0.05, 0.1, 0.2, 0.4))
    assert cfg.token_grid() == (24, 32)


def test_unknown_preset_is_a_config_error():
    with pytest.raises(ConfigError, match="unknown config 'huge'"):
        get_config("huge")


@pytest.mark.parametrize(
    "text",
    ['{"name": "x", "bogus": 1}', '{"image": 3}', "not json", '{"points": {"voxel_size": 0.1, "nope": 2}}'],
)
def test_bad_config_dicts_are_refused(text):
    with pytest.raises(ConfigError):
        MatcherConfig.from_json(text)


def test_bad_image_size_is_refused():
    with pytest.raises(ConfigError, match="multiples of 80"):
        get_config("small").check_image_size(250, 320)
