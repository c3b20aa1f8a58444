"""paiworld.reference against hand-derived cases, and gradcheck of every reference op."""
import math

import pytest
import torch
import torch.nn.functional as F

from paiworld import ops, reference
from paiworld.reference.geo_rope import geo_rope_angles
from tests.utils import assert_close, random_geometry

F64 = torch.float64


def _single_token_geometry(ray_angle: float, pose_angle: float, D: int):
    """Geometry whose pair-0 angles of the ray and pose halves are the given values."""
    n = D // 4
    rays = torch.tensor([[[0.5, 0.0, 0.0]]], dtype=F64)
    pose = torch.zeros(1, 1, 12, dtype=F64)
    pose[0, 0, 0] = 0.25
    ray_freqs = torch.zeros(n, dtype=F64)
    pose_freqs = torch.zeros(n, dtype=F64)
    ray_freqs[0] = ray_angle / 0.5
    pose_freqs[0] = pose_angle / 0.25
    return rays, pose, ray_freqs, pose_freqs


@pytest.mark.parametrize("interleaved", [True, False])
def test_rotation_of_single_pairs(interleaved):
    D, a, b = 8, 0.7, -1.3
    rays, pose, rf, pf = _single_token_geometry(a, b, D)
    # first channel of the ray pair 0 and of the pose pair 0; their partners by layout
    ray_pair = (0, 1) if interleaved else (0, 2)
    pose_pair = (4, 5) if interleaved else (4, 6)
    for (c1, c2), angle in ((ray_pair, a), (pose_pair, b)):
        x = torch.zeros(1, 1, 1, D, dtype=F64)
        x[..., c1] = 1.0
        y = reference.geo_rope(x, rays, pose, rf, pf, num_views=1, interleaved=interleaved)
        expected = torch.zeros(D, dtype=F64)
        expected[c1], expected[c2] = math.cos(angle), math.sin(angle)
        assert_close(f"rotated e_{c1}", y.flatten(), expected, atol=1e-14)
        x = torch.zeros(1, 1, 1, D, dtype=F64)
        x[..., c2] = 1.0
        y = reference.geo_rope(x, rays, pose, rf, pf, num_views=1, interleaved=interleaved)
        expected = torch.zeros(D, dtype=F64)
        expected[c1], expected[c2] = -math.sin(angle), math.cos(angle)
        assert_close(f"rotated e_{c2}", y.flatten(), expected, atol=1e-14)


def test_angles_follow_cyclic_expansion():
    B, V, L, D = 2, 3, 4, 64
    rays, pose, rf, pf = random_geometry(B, V * L, V, D, dtype=F64, device="cpu")
    theta = geo_rope_angles(rays, pose, rf, pf, V, F64)
    n = D // 4
    for j in (0, 1, 5, n - 1):
        assert_close(f"ray pair {j}", theta[..., j], rays[..., j % 3] * rf[j], atol=0)
        expected = pose[..., j % 12].repeat_interleave(L, dim=1) * pf[j]
        assert_close(f"pose pair {j}", theta[..., n + j], expected, atol=0)


@pytest.mark.parametrize("interleaved", [True, False])
def test_rotation_preserves_norm_and_relative_dot(interleaved):
    B, V, L, H, D = 1, 2, 3, 2, 32
    rays, pose, rf, pf = random_geometry(B, V * L, V, D, dtype=F64, device="cpu")
    q = torch.randn(B, V * L, H, D, dtype=F64)
    k = torch.randn(B, V * L, H, D, dtype=F64)
    qr, kr = reference.geo_rope_qk(q, k, rays, pose, rf, pf, num_views=V, interleaved=interleaved)
    assert_close("norm", qr.norm(dim=-1), q.norm(dim=-1), atol=1e-12)
    # tokens 0 and 1 of view 0 given one ray: their rotated dot product is the plain one
    rays[:, 1] = rays[:, 0]
    qr, kr = reference.geo_rope_qk(q, k, rays, pose, rf, pf, num_views=V, interleaved=interleaved)
    assert_close("relative dot", (qr[:, 0] * kr[:, 1]).sum(-1), (q[:, 0] * k[:, 1]).sum(-1),
                 atol=1e-12)


@pytest.mark.parametrize("zero_geometry", [False, True])
def test_attention_without_geometry_equals_sdpa(zero_geometry):
    B, V, L, H, D = 2, 3, 5, 2, 16
    q, k, v = (torch.randn(B, V * L, H, D, dtype=F64) for _ in range(3))
    geo = {}
    if zero_geometry:
        rays, pose, rf, pf = random_geometry(B, V * L, V, D, dtype=F64, device="cpu")
        geo = dict(rays=torch.zeros_like(rays), pose=torch.zeros_like(pose), ray_freqs=rf,
                   pose_freqs=pf)
    out, lse = reference.cross_view_attention(q, k, v, num_views=V, return_lse=True, **geo)
    sdpa = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2),
                                          v.transpose(1, 2)).transpose(1, 2)
    assert_close("out", out, sdpa, atol=1e-12)
    scores = q.transpose(1, 2) @ k.transpose(1, 2).transpose(-1, -2) / math.sqrt(D)
    assert_close("lse", lse, torch.logsumexp(scores, -1), atol=1e-12)


def test_attention_softmax_scale_and_rotation():
    B, V, L, H, D = 1, 2, 4, 3, 32
    q, k, v = (torch.randn(B, V * L, H, D, dtype=F64) for _ in range(3))
    rays, pose, rf, pf = random_geometry(B, V * L, V, D, dtype=F64, device="cpu")
    out = reference.cross_view_attention(q, k, v, num_views=V, rays=rays, pose=pose,
                                         ray_freqs=rf, pose_freqs=pf, softmax_scale=0.3)
    qr, kr = reference.geo_rope_qk(q, k, rays, pose, rf, pf, num_views=V)
    expected = F.scaled_dot_product_attention(qr.transpose(1, 2), kr.transpose(1, 2),
                                              v.transpose(1, 2), scale=0.3).transpose(1, 2)
    assert_close("out", out, expected, atol=1e-12)


def test_relation_loss_of_identical_features_is_zero():
    f = torch.randn(2, 9, 5, dtype=F64)
    anchors = torch.randint(0, 9, (2, 4))
    loss = reference.relation_loss(f.clone().requires_grad_(), f * 3.0, anchors)
    assert loss.item() == pytest.approx(0.0, abs=1e-15)


def test_relation_loss_hand_case():
    f_model = torch.tensor([[[1.0, 0.0], [0.0, 2.0], [0.0, 0.0]]], dtype=F64)  # zero row too
    f_teacher = torch.tensor([[[1.0, 1.0], [1.0, 1.0], [3.0, 0.0]]], dtype=F64)
    anchors = torch.tensor([[0]])
    # model cosines to row 0: [1, 0, 0]; teacher: [1, 1, cos45]; diffs [0, -1, -0.7071]
    d = torch.tensor([0.0, -1.0, -math.sqrt(0.5)], dtype=F64)
    for beta in (1.0, 0.5, 0.0):
        ad = d.abs()
        per = torch.where(ad < beta, 0.5 * d * d / max(beta, 1e-300), ad - 0.5 * beta)
        loss = reference.relation_loss(f_model, f_teacher, anchors, beta=beta)
        assert loss.item() == pytest.approx(per.mean().item(), abs=1e-15), f"beta={beta}"


def test_repa_anchors_reproducible_unique_and_clamped():
    g = torch.Generator().manual_seed(3)
    a = reference.draw_anchors(4, 10, 6, generator=g)
    b = reference.draw_anchors(4, 10, 6, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a, b) and a.shape == (4, 6)
    assert all(len(set(row.tolist())) == 6 for row in a)
    assert reference.draw_anchors(2, 5, 99, generator=g).shape == (2, 5)


def test_latent_3d_repa_loss_parts():
    B, T, N, C = 2, 3, 8, 6
    fm = torch.randn(B, T * N, C, dtype=F64)
    ft = torch.randn(B, T * N, 4, dtype=F64)
    loss, parts = reference.latent_3d_repa_loss(fm, ft, num_frames=T, spatial_anchors=3,
                                                temporal_anchors=5,
                                                generator=torch.Generator().manual_seed(0))
    assert_close("sum of parts", loss, parts["spatial"] + parts["temporal"], atol=0)
    g = torch.Generator().manual_seed(0)
    a_s = reference.draw_anchors(B * T, N, 3, generator=g)
    a_t = reference.draw_anchors(B, T * N, 5, generator=g)
    spatial = reference.relation_loss(fm.reshape(B * T, N, C), ft.reshape(B * T, N, 4), a_s)
    assert_close("spatial", parts["spatial"], spatial, atol=0)
    assert_close("temporal", parts["temporal"], reference.relation_loss(fm, ft, a_t), atol=0)


# --- gradcheck of every reference op, float64 ---------------------------------------------

@pytest.mark.parametrize("interleaved", [True, False])
def test_gradcheck_geo_rope(interleaved):
    B, V, L, H, D = 1, 3, 2, 2, 8
    rays, pose, rf, pf = random_geometry(B, V * L, V, D, dtype=F64, device="cpu")
    x = torch.randn(B, V * L, H, D, dtype=F64, requires_grad=True)
    k = torch.randn(B, V * L, H, D, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda x: reference.geo_rope(x, rays, pose, rf, pf, num_views=V, interleaved=interleaved),
        (x,))
    assert torch.autograd.gradcheck(
        lambda q, k: reference.geo_rope_qk(q, k, rays, pose, rf, pf, num_views=V,
                                           interleaved=interleaved), (x, k))


@pytest.mark.parametrize("geometry", [False, True])
def test_gradcheck_cross_view_attention(geometry):
    B, V, L, H, D = 1, 2, 3, 2, 8
    q, k, v = (torch.randn(B, V * L, H, D, dtype=F64, requires_grad=True) for _ in range(3))
    geo = {}
    if geometry:
        rays, pose, rf, pf = random_geometry(B, V * L, V, D, dtype=F64, device="cpu")
        geo = dict(rays=rays, pose=pose, ray_freqs=rf, pose_freqs=pf, interleaved=False)
    assert torch.autograd.gradcheck(
        lambda q, k, v: reference.cross_view_attention(q, k, v, num_views=V, return_lse=True,
                                                       **geo), (q, k, v))


def test_gradcheck_relation_losses():
    fm = torch.randn(2, 7, 5, dtype=F64, requires_grad=True)
    ft = torch.randn(2, 7, 3, dtype=F64)
    anchors = torch.tensor([[0, 3, 3], [6, 1, 2]])  # a repeated anchor
    for beta in (1.0, 0.05):
        assert torch.autograd.gradcheck(
            lambda f: reference.relation_loss(f, ft, anchors, beta=beta), (fm,))
    fm2 = torch.randn(1, 2 * 6, 4, dtype=F64, requires_grad=True)
    ft2 = torch.randn(1, 2 * 6, 4, dtype=F64)
    assert torch.autograd.gradcheck(
        lambda f: reference.latent_3d_repa_loss(
            f, ft2, num_frames=2, spatial_anchors=3, temporal_anchors=4,
            generator=torch.Generator().manual_seed(1))[0], (fm2,))


# --- the public ops on the reference backend ----------------------------------------------

def test_ops_reference_backend_matches_reference_module():
    B, V, L, H, D = 2, 3, 4, 2, 16
    q, k, v = (torch.randn(B, V * L, H, D) for _ in range(3))
    rays, pose, rf, pf = random_geometry(B, V * L, V, D, device="cpu")
    geo = dict(rays=rays, pose=pose, ray_freqs=rf, pose_freqs=pf)
    for name, got, expected in (
        ("geo_rope", ops.geo_rope(q, rays, pose, rf, pf, num_views=V, backend="reference"),
         reference.geo_rope(q, rays, pose, rf, pf, num_views=V)),
        ("attention", ops.cross_view_attention(q, k, v, num_views=V, backend="reference", **geo),
         reference.cross_view_attention(q, k, v, num_views=V, **geo)),
        ("attention auto", ops.cross_view_attention(q, k, v, num_views=V, **geo),
         reference.cross_view_attention(q, k, v, num_views=V, **geo)),
    ):
        assert_close(name, got, expected, atol=1e-5)


def test_ops_default_frequencies_and_no_geometry_identity():
    B, V, L, H, D = 1, 2, 3, 1, 16
    q, k, v = (torch.randn(B, V * L, H, D) for _ in range(3))
    rays, pose, rf, pf = random_geometry(B, V * L, V, D, device="cpu")
    out = ops.cross_view_attention(q, k, v, num_views=V, rays=rays, pose=pose,
                                   backend="reference")
    expected = reference.cross_view_attention(q, k, v, num_views=V, rays=rays, pose=pose,
                                              ray_freqs=rf, pose_freqs=pf)
    assert_close("default freqs", out, expected, atol=0)
    bare = reference.cross_view_attention(q, k, v, num_views=V, rays=rays, pose=pose)
    assert_close("reference default freqs", bare, expected, atol=0)
    qr, kr = ops.geo_rope_qk(q, k, None, None, None, None, num_views=V)
    assert qr is q and kr is k


@pytest.mark.parametrize("op", ["geo_rope", "attention", "relation"])
def test_nan_in_nan_out(op):
    B, V, L, H, D = 1, 2, 3, 2, 8
    q, k, v = (torch.randn(B, V * L, H, D) for _ in range(3))
    q[0, 1, 0, 2] = float("nan")
    rays, pose, rf, pf = random_geometry(B, V * L, V, D, device="cpu")
    if op == "geo_rope":
        out = ops.geo_rope(q, rays, pose, rf, pf, num_views=V, backend="reference")
        assert out[0, 1, 0].isnan().any() and not out[0, 0].isnan().any()
    elif op == "attention":
        out = ops.cross_view_attention(q, k, v, num_views=V, backend="reference")
        assert out[0, 1, 0].isnan().all()
    else:
        f = torch.randn(1, 6, 4)
        f[0, 2, 1] = float("nan")
        loss = ops.relation_loss(f, torch.randn(1, 6, 4), torch.tensor([[0, 1]]),
                                 backend="reference")
        assert loss.isnan()
