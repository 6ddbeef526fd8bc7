"""Matcher shapes, normalisation and the encode/match_tokens split (tiny config)."""

import pytest
import torch

from m23d.models import Encoded, build_matcher
from m23d.models.example_inputs import example_inputs
from m23d.models.image_backbone import ImageBackbone
from m23d.models.layers import group_count
from m23d.models.positional_encoding import FourierEmbedding, token_coordinates
from m23d_infer import graph_io
from m23d_infer.config import get_config, tiny_config
from m23d_infer.errors import ConfigError, InputShapeError


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    cfg = tiny_config()
    inputs = example_inputs(cfg, num_points=1500, seed=0)
    args = [torch.from_numpy(inputs[n]) for n in graph_io.input_names(cfg.points.num_stages)]
    return cfg, build_matcher(cfg).eval(), args


def _split(cfg, args):
    s = cfg.points.num_stages
    return args[0], args[1 : 1 + s], args[1 + s : 1 + 2 * s], args[1 + 2 * s : 3 * s], args[3 * s :]


def test_forward_shapes_and_normalisation(tiny):
    cfg, m, args = tiny
    with torch.no_grad():
        img_coarse, img_fine, pcd_coarse, pcd_fine = m(*args)
    h, w = cfg.image_size()
    gh, gw = cfg.token_grid()
    nodes = sum((gh >> level) * (gw >> level) for level in range(cfg.patches.image_levels))
    s = cfg.patches.pixel_stride
    n0, n_last = args[1].shape[0], args[cfg.points.num_stages].shape[0]
    assert img_coarse.shape == (nodes, cfg.transformer.coarse_dim)
    assert img_fine.shape == (1, cfg.image.fine_dim, h // s, w // s)
    assert pcd_coarse.shape == (n_last, cfg.transformer.coarse_dim)
    assert pcd_fine.shape == (n0, cfg.points.fine_dim)
    for out, dim in ((img_coarse, 1), (img_fine, 1), (pcd_coarse, 1), (pcd_fine, 1)):
        assert torch.isfinite(out).all()
        torch.testing.assert_close(out.norm(dim=dim), torch.ones_like(out.norm(dim=dim)), atol=1e-5, rtol=0)


def test_encode_then_match_tokens_equals_forward(tiny):
    cfg, m, args = tiny
    image, points, neighbors, sub, up = _split(cfg, args)
    with torch.no_grad():
        enc = m.encode(image, points, neighbors, sub, up)
        img_coarse, pcd_coarse = m.match_tokens(enc.img_tokens, enc.pcd_tokens, enc.token_grid)
        ref = m(*args)
    assert isinstance(enc, Encoded)
    gh, gw = cfg.token_grid()
    d = cfg.transformer.d_model
    assert tuple(enc.token_grid) == (gh, gw)
    assert enc.img_tokens.shape == enc.img_pos.shape == (gh * gw, d)
    assert enc.pcd_tokens.shape == enc.pcd_pos.shape == (points[-1].shape[0], d)
    torch.testing.assert_close(img_coarse, ref[0])
    torch.testing.assert_close(pcd_coarse, ref[2])
    torch.testing.assert_close(enc.img_fine, ref[1])
    torch.testing.assert_close(enc.pcd_fine, ref[3])


def test_other_image_size_changes_token_grid(tiny):
    cfg, m, args = tiny
    d = cfg.image_divisor()
    image = torch.zeros(1, 1, 2 * d, d)
    with torch.no_grad():
        img_coarse, img_fine, _, _ = m(image, *args[1:])
    gh, gw = cfg.token_grid(2 * d, d)
    assert img_coarse.shape[0] == sum((gh >> level) * (gw >> level) for level in range(cfg.patches.image_levels))
    assert img_fine.shape[2:] == (2 * d // cfg.patches.pixel_stride, d // cfg.patches.pixel_stride)


def test_bad_inputs_raise_library_errors(tiny):
    cfg, m, args = tiny
    with pytest.raises(InputShapeError, match="point-pyramid tensors"):
        m(*args[:-1])
    with pytest.raises(ConfigError, match="multiples of"):
        m(torch.zeros(1, 1, cfg.image_divisor() + 8, cfg.image_divisor()), *args[1:])


def test_strided_fine_map_equals_full_resolution_subsampled():
    cfg = tiny_config()
    torch.manual_seed(1)
    net = ImageBackbone(cfg.image).eval()
    x = torch.randn(1, 1, 64, 96)
    with torch.no_grad():
        coarse, full = net(x, fine_stride=1)
        _, strided = net(x, fine_stride=2)
    assert coarse.shape == (1, cfg.image.coarse_dim, 8, 12)
    assert full.shape == (1, cfg.image.fine_dim, 64, 96)
    torch.testing.assert_close(strided, full[..., ::2, ::2])


def test_group_count():
    assert group_count(512, 32, 8) == 32
    assert group_count(128, 32, 8) == 16
    assert group_count(8, 32, 8) == 1
    assert group_count(24, 32, 16) == 1
    assert group_count(48, 32, 8) == 6
    assert group_count(2, 4) == 2
    assert group_count(6, 4) == 3  # lowered to a divisor


def test_fourier_embedding_layout():
    emb = FourierEmbedding(3)
    x = torch.tensor([[0.5, -1.0]])
    out = emb(x)
    assert out.shape == (1, 2 * 7)
    f = torch.tensor([1.0, 2.0, 4.0])
    torch.testing.assert_close(out[0, :6], torch.cat([torch.sin(0.5 * f), torch.cos(0.5 * f)]))
    torch.testing.assert_close(out[0, -2:], x[0])


def test_token_coordinates_row_major_normalised():
    c = token_coordinates(2, 3, torch.zeros(1))
    expected = torch.tensor([[-1, -1], [-1, 0], [-1, 1], [1, -1], [1, 0], [1, 1]], dtype=torch.float32)
    torch.testing.assert_close(c, expected)
    assert token_coordinates(1, 1, torch.zeros(1)).tolist() == [[-1.0, -1.0]]


def test_presets_build_and_paper_size_is_near_published():
    from m23d.models import count_parameters

    paper = count_parameters(build_matcher(get_config("paper")))
    assert 27e6 < paper < 31e6  # 2D3D-MATR: 28.2 M, M23D: 28.6 M
    assert count_parameters(build_matcher(get_config("small"))) < paper / 4


def test_point_group_norm_equals_group_norm():
    from m23d.models.layers import PointGroupNorm

    torch.manual_seed(0)
    norm = PointGroupNorm(48, 32)
    with torch.no_grad():
        norm.weight.normal_()
        norm.bias.normal_()
    ref = torch.nn.GroupNorm(norm.num_groups, 48)
    ref.load_state_dict(norm.state_dict())
    x = torch.randn(300, 48) * 3 + 1
    torch.testing.assert_close(norm(x), ref(x.T[None])[0].T)
