"""Every validation rule of paiworld.ops gives a clear error naming the argument."""
import pytest
import torch

import paiworld._cpp
from paiworld import ops
from paiworld.ops import BackendUnavailableError
from tests.utils import random_geometry

B, V, L, H, D = 1, 3, 2, 2, 16
S = V * L


@pytest.fixture
def qkv():
    return tuple(torch.randn(B, S, H, D) for _ in range(3))


@pytest.fixture
def geo():
    return random_geometry(B, S, V, D, device="cpu")


def _rope(x, geo, **kw):
    rays, pose, rf, pf = geo
    args = dict(rays=rays, pose=pose, ray_freqs=rf, pose_freqs=pf)
    args.update(kw)
    return ops.geo_rope(x, args["rays"], args["pose"], args["ray_freqs"], args["pose_freqs"],
                        num_views=args.get("num_views", V), backend="reference",
                        **({"interleaved": kw["interleaved"]} if "interleaved" in kw else {}))


@pytest.mark.parametrize("x, exc, match", [
    (torch.randn(B, S, D), ValueError, r"x must have shape \(B, S, H, D\)"),
    (torch.randint(0, 3, (B, S, H, D)), TypeError, "x must have dtype"),
    ([[1.0]], TypeError, "x must be a torch.Tensor"),
    (torch.randn(B, S, H, 18), ValueError, "multiple of 4"),
    (torch.randn(B, S, H, 260), ValueError, "<= 256"),
    (torch.randn(B, S, H, 0), ValueError, "^x: head dim D must be a positive multiple of 4"),
])
def test_token_tensor_rules(geo, x, exc, match):
    with pytest.raises(exc, match=match):
        ops.geo_rope(x, *geo, num_views=V, backend="reference")


def test_views_must_divide_tokens(qkv):
    q = torch.randn(B, S + 1, H, D)
    with pytest.raises(ValueError, match="multiple of num_views"):
        ops.cross_view_attention(q, q, q, num_views=V)
    with pytest.raises(ValueError, match="num_views must be >= 1"):
        ops.cross_view_attention(*qkv, num_views=0)
    with pytest.raises(TypeError, match="num_views must be an int"):
        ops.cross_view_attention(*qkv, num_views=3.0)


@pytest.mark.parametrize("field, value, exc, match", [
    ("rays", torch.randn(B, S, 2), ValueError, "rays must have shape"),
    ("rays", torch.randn(B, S, 3, dtype=torch.float16), TypeError, "rays must have dtype"),
    ("pose", torch.randn(B, V + 1, 12), ValueError, "pose must have shape"),
    ("pose", torch.randn(B, V, 12, 1), ValueError, "pose must have shape"),
    ("ray_freqs", torch.randn(D // 2), ValueError, "ray_freqs must have shape"),
    ("pose_freqs", torch.randn(D // 4).long(), TypeError, "pose_freqs must have dtype"),
    ("rays", torch.randn(B, S, 3, device="meta"), ValueError, "rays is on meta"),
])
def test_geometry_rules(qkv, geo, field, value, exc, match):
    with pytest.raises(exc, match=match):
        _rope(qkv[0], geo, **{field: value})


def test_interleaved_must_be_bool(qkv, geo):
    with pytest.raises(TypeError, match="interleaved must be a bool"):
        _rope(qkv[0], geo, interleaved=1)


def test_qk_must_match(qkv, geo):
    q, k, _ = qkv
    with pytest.raises(ValueError, match="k must have the shape of q"):
        ops.geo_rope_qk(q, k[:, :, :1], *geo, num_views=V)
    with pytest.raises(TypeError, match="k must have the dtype of q"):
        ops.geo_rope_qk(q, k.double(), *geo, num_views=V)
    with pytest.raises(ValueError, match="k is on meta"):
        ops.geo_rope_qk(q, k.to("meta"), *geo, num_views=V)


def test_attention_geometry_rules(qkv, geo):
    rays, pose, rf, pf = geo
    with pytest.raises(ValueError, match="rays and pose must be given together"):
        ops.cross_view_attention(*qkv, num_views=V, rays=rays)
    with pytest.raises(ValueError, match="ray_freqs, pose_freqs given without rays"):
        ops.cross_view_attention(*qkv, num_views=V, ray_freqs=rf, pose_freqs=pf)
    with pytest.raises(ValueError, match="ray_freqs and pose_freqs must be given together"):
        ops.cross_view_attention(*qkv, num_views=V, rays=rays, pose=pose, ray_freqs=rf)
    with pytest.raises(ValueError, match="v must have the shape of k"):
        ops.cross_view_attention(qkv[0], qkv[1], qkv[2][:, :, :1], num_views=V)
    with pytest.raises(TypeError, match="softmax_scale must be a float"):
        ops.cross_view_attention(*qkv, num_views=V, softmax_scale="0.1")
    with pytest.raises(ValueError, match="softmax_scale must be finite"):
        ops.cross_view_attention(*qkv, num_views=V, softmax_scale=float("inf"))
    with pytest.raises(ValueError, match="return_lse=True is not supported by backend 'sdpa'"):
        ops.cross_view_attention(*qkv, num_views=V, return_lse=True, backend="sdpa")


def test_backend_rules(qkv, geo, monkeypatch):
    with pytest.raises(ValueError, match="backend must be one of"):
        ops.geo_rope(qkv[0], *geo, num_views=V, backend="cuda")
    with pytest.raises(TypeError, match="backend must be a str"):
        ops.geo_rope(qkv[0], *geo, num_views=V, backend=None)
    with pytest.raises(ValueError, match="backend must be one of"):
        ops.geo_rope(qkv[0], *geo, num_views=V, backend="sdpa")
    monkeypatch.setenv("TRITON_INTERPRET", "0")
    with pytest.raises(BackendUnavailableError, match="needs CUDA tensors"):
        ops.geo_rope(qkv[0], *geo, num_views=V, backend="triton")
    monkeypatch.setattr(paiworld._cpp, "unavailable_reason", lambda: "simulated: no compiler")
    for call in (lambda: ops.geo_rope(qkv[0], *geo, num_views=V, backend="cpp"),
                 lambda: ops.cross_view_attention(*qkv, num_views=V, backend="cpp"),
                 lambda: ops.relation_loss(torch.randn(1, 4, 3), torch.randn(1, 4, 3),
                                           torch.tensor([[0]]), backend="cpp")):
        with pytest.raises(BackendUnavailableError, match="simulated: no compiler"):
            call()
    assert ops.available_backends("geo_rope", "cpu") == ["reference"]
    out = ops.geo_rope(qkv[0], *geo, num_views=V)  # auto falls back to the reference
    assert out.shape == qkv[0].shape


def test_cpp_backend_rejects_non_cpu_tensors(geo):
    x = torch.randn(B, S, H, D, device="meta")
    meta_geo = tuple(t.to("meta") for t in geo)
    with pytest.raises(BackendUnavailableError, match="runs on CPU tensors"):
        ops.geo_rope(x, *meta_geo, num_views=V, backend="cpp")


@pytest.fixture
def features():
    return torch.randn(2, 10, 6), torch.randn(2, 10, 4)


@pytest.mark.parametrize("anchors, exc, match", [
    (torch.tensor([[0, 10], [1, 2]]), ValueError, r"anchors must lie in \[0, M=10\)"),
    (torch.tensor([[0, -1], [1, 2]]), ValueError, r"anchors must lie in \[0, M=10\)"),
    (torch.tensor([[0, 1], [1, 2]], dtype=torch.int32), TypeError, "anchors must have dtype"),
    (torch.tensor([[0, 1]]), ValueError, r"anchors must have shape \(G, K\) with G=2"),
    (torch.zeros(2, 0, dtype=torch.long), ValueError, "at least one anchor"),
    (torch.tensor([0, 1]), ValueError, r"anchors must have shape \(G, K\)"),
])
def test_anchor_rules(features, anchors, exc, match):
    with pytest.raises(exc, match=match):
        ops.relation_loss(*features, anchors)


def test_feature_rules(features):
    fm, ft = features
    anchors = torch.tensor([[0], [1]])
    with pytest.raises(ValueError, match="f_teacher requires grad"):
        ops.relation_loss(fm, ft.clone().requires_grad_(), anchors)
    with pytest.raises(ValueError, match="f_teacher must match f_model"):
        ops.relation_loss(fm, torch.randn(2, 9, 4), anchors)
    with pytest.raises(ValueError, match=r"f_model must have shape \(G, M, C\)"):
        ops.relation_loss(fm[0], fm[0], anchors)
    with pytest.raises(TypeError, match="f_teacher must have dtype"):
        ops.relation_loss(fm, ft.long(), anchors)
    with pytest.raises(ValueError, match="f_teacher is on meta"):
        ops.relation_loss(fm, ft.to("meta"), anchors)
    with pytest.raises(ValueError, match="beta must be finite and >= 0"):
        ops.relation_loss(fm, ft, anchors, beta=-1.0)
    with pytest.raises(TypeError, match="beta must be a float"):
        ops.relation_loss(fm, ft, anchors, beta="1")


def test_repa_rules(features):
    fm, ft = features
    with pytest.raises(ValueError, match="not a multiple of num_frames=3"):
        ops.latent_3d_repa_loss(fm, ft, num_frames=3)
    with pytest.raises(ValueError, match="num_frames must be >= 1"):
        ops.latent_3d_repa_loss(fm, ft, num_frames=0)
    with pytest.raises(ValueError, match="spatial_anchors must be >= 1"):
        ops.latent_3d_repa_loss(fm, ft, num_frames=2, spatial_anchors=0)
    with pytest.raises(TypeError, match="generator must be a torch.Generator"):
        ops.latent_3d_repa_loss(fm, ft, num_frames=2, generator=0)
    with pytest.raises(ValueError, match="f_teacher requires grad"):
        ops.latent_3d_repa_loss(fm, ft.clone().requires_grad_(), num_frames=2)


def test_head_dim_zero_is_a_clear_error_on_every_op():
    q = torch.randn(B, S, H, 0)
    for name, call in (("q", lambda: ops.cross_view_attention(q, q, q, num_views=V)),
                       ("q", lambda: ops.geo_rope_qk(q, q, None, None, None, None,
                                                     num_views=V)),
                       ("x", lambda: ops.geo_rope(q, None, None, None, None, num_views=V))):
        with pytest.raises(ValueError, match=f"^{name}: head dim D must be a positive"):
            call()


@pytest.mark.parametrize("backend", ["reference", "cpp", "triton"])
def test_empty_groups_give_the_mean_over_no_entries(backend):
    """G = 0 groups: a NaN loss, as the reference's mean over no entries, and an empty
    gradient; an empty batch in Latent 3D-REPA likewise."""
    if backend not in ops.available_backends("relation_loss", "cpu"):
        pytest.skip(f"backend {backend!r} unavailable here")
    f = torch.randn(0, 5, 8, requires_grad=True)
    loss = ops.relation_loss(f, torch.randn(0, 5, 4), torch.zeros(0, 2, dtype=torch.long),
                             backend=backend)
    assert loss.shape == () and bool(loss.isnan()), f"{backend}: {loss}"
    (grad,) = torch.autograd.grad(loss, f)
    assert grad.shape == f.shape
    total, parts = ops.latent_3d_repa_loss(torch.randn(0, 6, 8), torch.randn(0, 6, 4),
                                           num_frames=2, backend=backend)
    assert bool(total.isnan()) and all(bool(p.isnan()) for p in parts.values()), parts


def test_repa_without_tokens_is_a_clear_error():
    with pytest.raises(ValueError, match="^f_model has no tokens"):
        ops.latent_3d_repa_loss(torch.randn(2, 0, 8), torch.randn(2, 0, 4), num_frames=2)


def _second_order(backend, op):
    """``d/dx sum((dL/dx)^2)`` through ``backend``: a tensor, or the error it raises."""
    if op == "relation_loss":
        x = torch.randn(2, 9, 8, requires_grad=True)
        loss = ops.relation_loss(x, torch.randn(2, 9, 4), torch.randint(0, 9, (2, 3)),
                                 backend=backend)
    elif op == "cross_view_attention":
        x = torch.randn(1, S, H, D, requires_grad=True)
        rays, pose, _, _ = random_geometry(1, S, V, D, device="cpu")
        loss = ops.cross_view_attention(x, x, x, num_views=V, rays=rays, pose=pose,
                                        backend=backend).pow(2).sum()
    else:
        x = torch.randn(1, S, H, D, requires_grad=True)
        loss = ops.geo_rope(x, *random_geometry(1, S, V, D, device="cpu"), num_views=V,
                            backend=backend).pow(3).sum()
    (grad,) = torch.autograd.grad(loss, x, create_graph=True)
    return torch.autograd.grad(grad.pow(2).sum(), x)[0]


@pytest.mark.parametrize("op, backend", [
    ("relation_loss", "cpp"), ("relation_loss", "triton"), ("cross_view_attention", "triton"),
    ("cross_view_attention", "sdpa"), ("cross_view_attention", "cpp"),
    ("geo_rope", "cpp"), ("geo_rope", "triton"),
])
def test_double_backward_is_computed_or_a_clear_error(op, backend):
    """Second-order gradients: the Geo-RoPE backends compute them (as the reference does),
    the fused relation loss and attention (and SDPA's kernels) raise one clear error, never
    a silent zero or an error naming an ATen kernel."""
    if backend not in ops.available_backends(op, "cpu"):
        pytest.skip(f"backend {backend!r} unavailable here")
    torch.manual_seed(0)
    if op != "geo_rope":
        with pytest.raises(RuntimeError, match=f"^{op}: double backward .* {backend} backend"):
            _second_order(backend, op)
        return
    got = _second_order(backend, op)
    torch.manual_seed(0)
    want = _second_order("reference", op)
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)


def _unused_output_grads(op, backend):
    """The inputs' gradients when only the first output of ``op`` enters the loss."""
    B_, S_, H_, D_, V_ = 1, 6, 2, 16, 2
    geo = random_geometry(B_, S_, V_, D_, device="cpu")
    tokens = [torch.randn(B_, S_, H_, D_, requires_grad=True) for _ in range(3)]
    if op == "geo_rope_qk":
        q_rot, _ = ops.geo_rope_qk(*tokens[:2], *geo, num_views=V_, backend=backend)
        q_rot.sum().backward()
        return {"q": tokens[0].grad, "k": tokens[1].grad}
    _, lse = ops.cross_view_attention(*tokens, num_views=V_, rays=geo[0], pose=geo[1],
                                      return_lse=True, backend=backend)
    lse.sum().backward()
    return dict(zip("qkv", (t.grad for t in tokens)))


@pytest.mark.parametrize("op, backend", [
    ("geo_rope_qk", "cpp"), ("geo_rope_qk", "triton"), ("cross_view_attention", "triton"),
])
def test_unused_output_gives_none_as_the_reference(op, backend):
    """An input that reaches the loss only through an unused output gets grad None (not a
    zero tensor), as autograd gives on the reference; the others get the reference's."""
    if backend not in ops.available_backends(op, "cpu"):
        pytest.skip(f"backend {backend!r} unavailable here")
    torch.manual_seed(0)
    got = _unused_output_grads(op, backend)
    torch.manual_seed(0)
    want = _unused_output_grads(op, "reference")
    for name in want:
        if want[name] is None:
            assert got[name] is None, f"{name}: got a {tuple(got[name].shape)} gradient, not None"
        else:
            torch.testing.assert_close(got[name], want[name], rtol=1e-4, atol=1e-4,
                                       msg=lambda m, n=name: f"d{n}: {m}")
