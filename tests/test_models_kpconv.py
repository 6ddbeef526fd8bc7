"""KPConv, the point-backbone helpers and kernel points on hand-built cases."""

import numpy as np
import pytest
import torch

from m23d.models.kpconv import SHADOW_COORD, KPConv, kernel_points
from m23d.models.point_backbone import PointBackbone, interpolate, max_pool
from m23d_infer.config import tiny_config


def _identity_kpconv(kernel_size=15, radius=1.0, sigma=0.8):
    """in_dim 1, out_dim = kernel_size, W[k, 0, k] = 1: output k = influence of kernel point k."""
    conv = KPConv(1, kernel_size, kernel_size, radius, sigma, seed=7)
    with torch.no_grad():
        conv.weight.zero_()
        for k in range(kernel_size):
            conv.weight[k, 0, k] = 1.0
    return conv


def test_single_neighbour_at_a_kernel_point():
    conv = _identity_kpconv()
    kp = conv.kernel_points
    j = 3
    q = torch.tensor([[0.2, -0.1, 0.3]])
    s = q + kp[j : j + 1]  # the one real support point sits on kernel point j
    feats = torch.tensor([[2.0]])
    idx = torch.tensor([[0, 1, 1, 1]])  # one real neighbour, three padding entries (index N = 1)
    out = conv(feats, q, s, idx)[0].detach()
    expected = 2.0 * torch.clamp(1 - (kp - kp[j]).norm(dim=1) / conv.sigma, min=0)
    # distances come from |n|^2 - 2n.x + |x|^2: at d = 0 float32 cancellation leaves ~3e-4 r,
    # an influence error below 5e-4 (see KPConv.forward); elsewhere the result is exact
    torch.testing.assert_close(out, expected, atol=1e-3, rtol=0)
    assert out[j] == pytest.approx(2.0, abs=1e-3)
    others = torch.arange(len(kp)) != j
    torch.testing.assert_close(out[others], expected[others], atol=1e-5, rtol=1e-5)
    # padding is ignored: the same result without padding columns
    torch.testing.assert_close(conv(feats, q, s, idx[:, :1])[0], out, atol=1e-3, rtol=0)


def test_normalised_by_real_neighbour_count():
    conv = _identity_kpconv()
    q = torch.zeros(1, 3)
    s = conv.kernel_points[[0, 0]]  # two identical supports at the centre
    feats = torch.tensor([[1.0], [1.0]])
    one = conv(feats[:1], q, s[:1], torch.tensor([[0, 1]]))
    two = conv(feats, q, s, torch.tensor([[0, 1, 2, 2]]))
    torch.testing.assert_close(one, two)


def test_query_without_neighbours_gives_zero():
    conv = KPConv(4, 5, 15, 0.1, 0.08, seed=1)
    out = conv(torch.randn(3, 4), torch.zeros(2, 3), torch.rand(3, 3), torch.full((2, 6), 3))
    assert torch.equal(out, torch.zeros(2, 5))


def test_kernel_points_layout_deterministic_and_stored():
    a = kernel_points(15, 0.5, seed=42, index=0)
    b = kernel_points(15, 0.5, seed=42, index=0)
    c = kernel_points(15, 0.5, seed=42, index=1)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)  # another layer: another rotation ...
    np.testing.assert_allclose(np.sort(np.linalg.norm(a, axis=1)), np.sort(np.linalg.norm(c, axis=1)), atol=1e-6)
    r = np.linalg.norm(a, axis=1)
    assert r[0] == 0.0 and r[1:].mean() == pytest.approx(0.66 * 0.5, rel=1e-5)
    d = np.linalg.norm(a[:, None] - a[None], axis=-1) + np.eye(15)
    assert d.min() > 0.25 * 0.5  # spread out, no clumps
    conv = KPConv(2, 3, 15, 0.5, 0.4, seed=42)
    assert "kernel_points" in conv.state_dict()


def test_max_pool_and_shadow_row():
    feats = torch.tensor([[1.0, -5.0], [3.0, -2.0]])
    out = max_pool(feats, torch.tensor([[0, 1], [0, 2], [2, 2]]))
    torch.testing.assert_close(out, torch.tensor([[3.0, -2.0], [1.0, 0.0], [0.0, 0.0]]))


def test_max_pool_gradient_path_equals_amax():
    # with a gradient, max_pool takes the winning rows by gather; values and (tie-free) gradient as amax's
    g = torch.Generator().manual_seed(0)
    feats = torch.randn(50, 8, generator=g)
    idx = torch.randint(0, 51, (30, 6), generator=g)  # 50 = the shadow row
    grad_out = torch.randn(30, 8, generator=g)
    a = feats.clone().requires_grad_(True)
    ref = torch.cat([a, torch.zeros_like(a[:1])])[idx].amax(dim=1)
    ref.backward(grad_out)
    b = feats.clone().requires_grad_(True)
    out = max_pool(b, idx)
    out.backward(grad_out)
    assert out.grad_fn is not None and torch.equal(out, ref.detach())
    torch.testing.assert_close(b.grad, a.grad)
    with torch.no_grad():
        assert torch.equal(max_pool(feats, idx), ref.detach())
    # an exact tie: the whole gradient goes to the first maximal neighbour
    t = torch.tensor([[2.0], [2.0]], requires_grad=True)
    max_pool(t, torch.tensor([[1, 0]])).sum().backward()
    assert t.grad.tolist() == [[0.0], [1.0]]


def test_inverse_squared_distance_interpolation():
    s = torch.tensor([[1.0, 0, 0], [0, 2.0, 0]])
    f = torch.tensor([[4.0], [8.0]])
    q = torch.zeros(2, 3)
    out = interpolate(f, q, s, torch.tensor([[0, 1, 2], [1, 2, 2]]))
    w1, w2 = 1.0, 0.25
    assert out[0, 0].item() == pytest.approx((4 * w1 + 8 * w2) / (w1 + w2))
    assert out[1, 0].item() == pytest.approx(8.0)
    # a coincident support dominates (and stays finite)
    out = interpolate(f, s[:1].clone(), s, torch.tensor([[1, 0]]))
    assert out[0, 0].item() == pytest.approx(4.0, rel=1e-4)


def test_point_backbone_shapes():
    from m23d.models.example_inputs import example_inputs

    cfg = tiny_config()
    inp = example_inputs(cfg, num_points=800)
    t = {k: torch.from_numpy(v) for k, v in inp.items()}
    s = cfg.points.num_stages
    net = PointBackbone(cfg.points).eval()
    coarse, fine = net(
        [t[f"points_{i}"] for i in range(s)],
        [t[f"neighbors_{i}"] for i in range(s)],
        [t[f"subsampling_{i}"] for i in range(s - 1)],
        [t[f"upsampling_{i}"] for i in range(s - 1)],
    )
    assert coarse.shape == (len(inp[f"points_{s - 1}"]), cfg.points.stage_dims[-1])
    assert fine.shape == (800, cfg.points.fine_dim)
    assert SHADOW_COORD > 100 * max(cfg.points.radii())
