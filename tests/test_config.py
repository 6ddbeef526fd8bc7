import json

import pytest

from m23d_infer.config import PRESETS, MatcherConfig, get_config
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


@pytest.mark.parametrize(
    "setting, match",
    [
        (dict(pnp_method="magsac"), "unknown pnp_method 'magsac'"),
        (dict(fine_min_score=float("nan")), r"fine_min_score must lie in \[0, 1\)"),
        (dict(fine_min_score=1.0), "fine_min_score"),
        (dict(coarse_topk=0), "coarse_topk must lie in"),
        (dict(coarse_topk=2.5), "coarse_topk must be an integer"),
        (dict(pnp_reprojection_px=float("inf")), "pnp_reprojection_px"),
        (dict(pnp_confidence=1.0), "pnp_confidence"),
        (dict(min_inlier_ratio=-0.1), "min_inlier_ratio"),
        (dict(refine_shrink=True), "refine_shrink must be a number"),
    ],
)
def test_bad_matching_settings_are_refused_where_they_are_made(setting, match):
    """A bad MatchingConfig value is a ConfigError when the config is built, by any route (not at the first pose)."""
    from m23d_infer.config import MatchingConfig

    with pytest.raises(ConfigError, match=match):
        MatchingConfig(**setting)
    with pytest.raises(ConfigError, match=match):
        get_config("tiny").with_matching(**setting)
    d = get_config("tiny").to_dict()
    d["matching"].update(setting)
    with pytest.raises(ConfigError, match=match):
        MatcherConfig.from_dict(d)


def test_matching_settings_accept_numpy_numbers_and_the_edges():
    import numpy as np

    from m23d_infer.config import MatchingConfig

    cfg = MatchingConfig(
        coarse_topk=np.int64(2), fine_min_score=np.float32(0.0), refine_radius_px=0, min_inlier_ratio=1.0
    )
    assert cfg.coarse_topk == 2 and cfg.refine_radius_px == 0
