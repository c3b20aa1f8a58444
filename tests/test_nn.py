"""Tests of ``paiworld.nn`` (CPU, tiny shapes): shapes through every module, identity at init,
gradients, the flow-matching target, Euler sampling, teacher alignment, action maps."""
from __future__ import annotations

import math

import pytest
import torch

import paiworld
from paiworld import ops
from paiworld.nn import (
    Cameras,
    CrossViewAttention,
    GeoRoPE,
    Latent3DREPA,
    MultiViewDiT,
    MultiViewDiTBlock,
    MultiViewDiTConfig,
    REPAProjector,
    Rope3D,
    SpatialConcatAttention,
    TemporalAttention,
    align_teacher_features,
    euler_sample,
    flow_matching_loss,
    render_action_maps,
    timestep_embedding,
)
from tests.utils import assert_close

BACKEND = "reference"


def random_rotations(*shape, dtype=torch.float32, scale=0.4):
    """``(*shape, 3, 3)`` rotations ``exp([w]_x)`` of random axis-angles ``w``."""
    w = torch.randn(*shape, 3, dtype=dtype) * scale
    skew = torch.zeros(*shape, 3, 3, dtype=dtype)
    skew[..., 0, 1], skew[..., 0, 2], skew[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    skew = skew - skew.transpose(-1, -2)
    return torch.matrix_exp(skew)


def make_cameras(B, T, V, grid_hw, *, dtype=torch.float32, moving=True):
    """A rig of V cameras on the token grid; with ``moving`` every frame has its own pose."""
    h, w = grid_hw
    K = torch.tensor([[1.2 * w, 0.0, w / 2], [0.0, 1.2 * w, h / 2], [0.0, 0.0, 1.0]], dtype=dtype)
    K = K.expand(B, T, V, 3, 3).clone()
    frames = T if moving else 1
    R = random_rotations(B, frames, V, dtype=dtype).expand(B, T, V, 3, 3).clone()
    t = torch.randn(B, frames, V, 3, dtype=dtype).expand(B, T, V, 3).clone()
    return Cameras(K, R, t, grid_hw)


def perturb_zero_inits(module: torch.nn.Module, std: float = 0.3) -> None:
    """Give every zero-initialised (AdaLN-Zero / final) linear random weights."""
    with torch.no_grad():
        for p in module.parameters():
            if not p.any():
                p.normal_(0.0, std)


TINY = dict(latent_channels=3, patch_size=2, dim=32, depth=3, num_heads=2,
            cross_view_layers=(0, 2), spatial_concat_period=2, text_dim=6, repa_layer=1,
            mlp_ratio=2.0, attention_backend=BACKEND)


# ----------------------------------------------------------------------------- cameras

def test_cameras_rays_pose_per_frame():
    B, T, V, hw = 2, 3, 2, (3, 4)
    cams = make_cameras(B, T, V, hw)
    assert (cams.B, cams.T, cams.V, cams.grid_hw, cams.num_tokens) == (B, T, V, hw, 12)
    rays, pose = cams.rays(), cams.pose()
    assert rays.shape == (B * T, V * 12, 3) and pose.shape == (B * T, V, 12)
    for b, f, v in ((0, 0, 0), (1, 2, 1), (0, 1, 1)):
        expected = paiworld.camera_rays(cams.K[b, f, v], cams.R[b, f, v], hw)
        assert_close(f"rays[{b},{f},{v}]", rays[b * T + f, v * 12:(v + 1) * 12], expected,
                     atol=1e-6)
        assert_close(f"pose[{b},{f},{v}]", pose[b * T + f, v],
                     paiworld.pose_features(cams.R[b, f, v], cams.t[b, f, v]), atol=1e-6)
    assert not torch.allclose(pose[0], pose[1]), "a moving camera must change pose per frame"
    still = make_cameras(B, T, V, hw, moving=False)
    assert torch.equal(still.pose()[0], still.pose()[2])


def test_cameras_from_image_intrinsics_and_select_frames():
    B, T, V = 1, 4, 2
    cams = make_cameras(B, T, V, (4, 6), dtype=torch.float64)
    K_img = paiworld.scale_intrinsics(cams.K, (4, 6), (64, 96))
    again = Cameras.from_image_intrinsics(K_img, (64, 96), cams.R, cams.t, (4, 6))
    assert_close("K", again.K, cams.K, atol=1e-12)
    assert_close("rays", again.rays(), cams.rays(), atol=1e-12)
    shard = cams.select_frames(1, 3)
    assert shard.T == 2
    assert torch.equal(shard.rays().view(B, 2, -1, 3), cams.rays().view(B, T, -1, 3)[:, 1:3])
    assert cams.to(dtype=torch.float32).rays().dtype == torch.float32
    with pytest.raises(ValueError, match="start"):
        cams.select_frames(3, 3)


def test_cameras_validation():
    K = torch.eye(3).expand(1, 2, 3, 3, 3)
    R = torch.eye(3).expand(1, 2, 3, 3, 3)
    t = torch.zeros(1, 2, 3, 3)
    with pytest.raises(ValueError, match="t must have shape"):
        Cameras(K, R, t[:, :1], (2, 2))
    with pytest.raises(ValueError, match="K must have shape"):
        Cameras(K[0], R[0], t[0], (2, 2))
    with pytest.raises(TypeError, match="share a dtype"):
        Cameras(K, R.double(), t, (2, 2))
    with pytest.raises(TypeError, match="grid_hw"):
        Cameras(K, R, t, (2.0, 2))
    with pytest.raises(TypeError, match="float32 or float64"):
        Cameras(K.half(), R, t, (2, 2))


# ----------------------------------------------------------------------------- rotary

@pytest.mark.parametrize("head_dim", [16, 32])
def test_geo_rope_module_matches_op(head_dim):
    B, T, V, hw, H = 1, 2, 3, (2, 3), 2
    cams = make_cameras(B, T, V, hw)
    q = torch.randn(B * T, V * 6, H, head_dim)
    k = torch.randn(B * T, V * 6, H, head_dim)
    rope = GeoRoPE(head_dim, backend=BACKEND)
    assert rope.ray_freqs.shape == (head_dim // 4,) and rope.pose_freqs.dtype == torch.float32
    q_rot, k_rot = rope(q, k, cams)
    rf, pf = paiworld.geo_rope_frequencies(head_dim)
    eq, ek = ops.geo_rope_qk(q, k, cams.rays(), cams.pose(), rf, pf, num_views=V,
                             backend=BACKEND)
    assert torch.equal(q_rot, eq) and torch.equal(k_rot, ek)
    q2, _ = rope(q, k, rays=cams.rays(), pose=cams.pose(), num_views=V)
    assert torch.equal(q2, q_rot)
    with pytest.raises(ValueError, match="not both"):
        rope(q, k, cams, num_views=V)


@pytest.mark.parametrize("interleaved", [True, False])
def test_geo_rope_learnable_scale_gradients(interleaved):
    """The learned log-scale gets the gradient of the float64 Geo-RoPE definition."""
    B, T, V, hw, H, D = 1, 2, 2, (2, 2), 2, 16
    cams = make_cameras(B, T, V, hw, dtype=torch.float64)
    rope = GeoRoPE(D, learnable_scale=True, interleaved=interleaved, backend=BACKEND).double()
    with torch.no_grad():
        rope.ray_log_scale.normal_(0, 0.3)
        rope.pose_log_scale.normal_(0, 0.3)
    q = torch.randn(B * T, V * 4, H, D, dtype=torch.float64, requires_grad=True)
    k = torch.randn(B * T, V * 4, H, D, dtype=torch.float64, requires_grad=True)
    w_q, w_k = torch.randn_like(q), torch.randn_like(k)
    q_rot, k_rot = rope(q, k, cams)
    ((q_rot * w_q).sum() + (k_rot * w_k).sum()).backward()

    ray_ls = rope.ray_log_scale.detach().clone().requires_grad_()
    pose_ls = rope.pose_log_scale.detach().clone().requires_grad_()
    q_ref, k_ref = q.detach().clone().requires_grad_(), k.detach().clone().requires_grad_()
    rf = rope.ray_freqs.double() * ray_ls.exp()
    pf = rope.pose_freqs.double() * pose_ls.exp()
    eq, ek = paiworld.reference.geo_rope_qk(q_ref, k_ref, cams.rays(), cams.pose(), rf, pf,
                                             num_views=V, interleaved=interleaved)
    ((eq * w_q).sum() + (ek * w_k).sum()).backward()
    assert_close("q_rot", q_rot, eq, atol=1e-12)
    assert_close("k_rot", k_rot, ek, atol=1e-12)
    assert_close("dq", q.grad, q_ref.grad, atol=1e-12)
    assert_close("dk", k.grad, k_ref.grad, atol=1e-12)
    assert_close("d ray_log_scale", rope.ray_log_scale.grad, ray_ls.grad, atol=1e-10)
    assert_close("d pose_log_scale", rope.pose_log_scale.grad, pose_ls.grad, atol=1e-10)


def test_rope3d_relative_and_offset():
    D, T, hw = 16, 3, (2, 3)
    rope = Rope3D(D)
    assert rope.axes_dims == (8, 4, 4)
    full = rope.angles(T + 2, hw)
    assert full.shape == ((T + 2) * 6, D // 2)
    assert torch.equal(rope.angles(T, hw, frame_offset=2), full[2 * 6:])
    # Scores depend on position differences only: shift every frame by the same offset.
    q = torch.randn(1, T * 6, 2, D, dtype=torch.float64)
    k = torch.randn(1, T * 6, 2, D, dtype=torch.float64)
    q0, k0 = rope(q, k, T, hw)
    q7, k7 = rope(q, k, T, hw, frame_offset=7)
    scores0 = torch.einsum("bshd,bthd->bhst", q0, k0)
    scores7 = torch.einsum("bshd,bthd->bhst", q7, k7)
    assert_close("scores under a frame shift", scores7, scores0, atol=1e-10)
    assert_close("norm preserved", q0.norm(dim=-1), q.norm(dim=-1), atol=1e-12)
    with pytest.raises(ValueError, match="axes_dims"):
        Rope3D(4)


# ----------------------------------------------------------------------------- attention

def test_spatial_concat_attention_view_permutation():
    """Joint attention with Geo-RoPE is equivariant to reordering the views with their cameras."""
    B, T, V, hw, C = 1, 2, 3, (2, 2), 32
    cams = make_cameras(B, T, V, hw, dtype=torch.float64)
    attn = SpatialConcatAttention(C, 2, backend=BACKEND).double()
    x = torch.randn(B, T, V, 4, C, dtype=torch.float64)
    out = attn(x, cams)
    assert out.shape == x.shape
    perm = torch.tensor([2, 0, 1])
    cams_p = Cameras(cams.K[:, :, perm], cams.R[:, :, perm], cams.t[:, :, perm], hw)
    assert_close("permuted views", attn(x[:, :, perm], cams_p), out[:, :, perm], atol=1e-10)
    with pytest.raises(ValueError, match="do not match"):
        attn(x[:, :, :2], cams)


def test_temporal_attention_shapes_and_frame_offset():
    N, T, hw, C = 4, 3, (2, 3), 32
    attn = TemporalAttention(C, 2, backend=BACKEND).double()
    x = torch.randn(N, T, 6, C, dtype=torch.float64)
    out = attn(x, hw)
    assert out.shape == x.shape
    assert_close("global frame shift", attn(x, hw, frame_offset=5), out, atol=1e-10)
    with pytest.raises(ValueError, match="grid_hw"):
        attn(x, (3, 3))


@pytest.mark.parametrize("layer", ["spatial-concat", "temporal"])
def test_fused_head_norms_match_the_layers_apart(layer, monkeypatch):
    """With ``qk_norm`` the attention layers hand the head norms to the rotation
    (``ops.qk_norm_rope``); in float64 that gives the output and every parameter's gradient
    (the norm weights included) of the norms, rotation and attention run one by one."""
    import paiworld.nn.rope as nn_rope

    B, T, V, hw, C = 1, 2, 3, (2, 2), 32
    if layer == "spatial-concat":
        attn = SpatialConcatAttention(C, 2, backend=BACKEND).double()
        cams = make_cameras(B, T, V, hw, dtype=torch.float64)
        x = torch.randn(B, T, V, 4, C, dtype=torch.float64)
        run = lambda: attn(x, cams)  # noqa: E731
    else:
        attn = TemporalAttention(C, 2, backend=BACKEND).double()
        x = torch.randn(B * V, T, 4, C, dtype=torch.float64)
        run = lambda: attn(x, hw, frame_offset=1)  # noqa: E731
    with torch.no_grad():
        for norm in attn.qkv.norms():
            norm.weight.uniform_(0.5, 1.5)
    calls = []
    original = ops.qk_norm_rope
    monkeypatch.setattr(ops, "qk_norm_rope", lambda *a, **kw: calls.append(1) or original(*a, **kw))

    def output_and_grads():
        attn.zero_grad()
        out = run()
        out.square().sum().backward()
        return out, {n: p.grad.clone() for n, p in attn.named_parameters()}
    fused, fused_grads = output_and_grads()
    assert calls, "the layer did not fuse its head norms with the rotation"
    for rope_type in (nn_rope.GeoRoPE, nn_rope.Rope3D):
        monkeypatch.setattr(rope_type, "fuses_norms", lambda self: False)
    apart, apart_grads = output_and_grads()
    assert_close("output", fused, apart, atol=1e-12)
    for name, g in fused_grads.items():
        assert_close(f"grad of {name}", g, apart_grads[name], atol=1e-10)


def test_temporal_attention_attend_is_the_seam():
    """A subclass that overrides ``attend`` changes only the attention core."""
    class ScaledCore(TemporalAttention):
        def attend(self, q, k, v, frame_tokens):
            return 2.0 * super().attend(q, k, v, frame_tokens)

    base = TemporalAttention(32, 2, backend=BACKEND)
    other = ScaledCore(32, 2, backend=BACKEND)
    other.load_state_dict(base.state_dict())
    with torch.no_grad():
        base.proj.bias.zero_()
        other.proj.bias.zero_()
    x = torch.randn(2, 2, 4, 32)
    assert_close("overridden attend", other(x, (2, 2)), 2.0 * base(x, (2, 2)), atol=1e-5)


def test_cross_view_attention_identity_at_init_then_not():
    B, T, V, hw, C = 2, 2, 3, (2, 3), 32
    cams = make_cameras(B, T, V, hw)
    layer = CrossViewAttention(C, 4, cond_dim=8, backend=BACKEND)
    x, cond = torch.randn(B, T, V, 6, C), torch.randn(B, 8)
    assert torch.equal(layer(x, cond, cams), x)
    perturb_zero_inits(layer)
    out = layer(x, cond, cams)
    assert out.shape == x.shape and not torch.allclose(out, x)


@pytest.mark.parametrize("spatial_concat,cross_view", [(False, True), (True, False)])
def test_block_identity_at_init(spatial_concat, cross_view):
    B, T, V, hw, C = 1, 3, 2, (2, 2), 32
    cams = make_cameras(B, T, V, hw)
    block = MultiViewDiTBlock(C, 2, 16, spatial_concat=spatial_concat, cross_view=cross_view,
                              backend=BACKEND)
    x, cond = torch.randn(B, T, V, 4, C), torch.randn(B, 16)
    assert torch.equal(block(x, cond, cams), x)


def test_block_view_mixing():
    """Temporal blocks keep views apart; spatial-concat and cross-view blocks mix them."""
    B, T, V, hw, C = 1, 2, 2, (2, 2), 32
    cams = make_cameras(B, T, V, hw)
    x, cond = torch.randn(B, T, V, 4, C), torch.randn(B, 16)
    x2 = x.clone()
    x2[:, :, 1] += torch.randn_like(x2[:, :, 1])      # not a constant: LayerNorm removes those
    for spatial_concat, cross_view, mixes in ((False, False, False), (True, False, True),
                                              (False, True, True)):
        block = MultiViewDiTBlock(C, 2, 16, spatial_concat=spatial_concat,
                                  cross_view=cross_view, backend=BACKEND)
        perturb_zero_inits(block)
        view0, view0_2 = block(x, cond, cams)[:, :, 0], block(x2, cond, cams)[:, :, 0]
        assert torch.allclose(view0, view0_2, atol=1e-6) != mixes, (
            f"spatial_concat={spatial_concat}, cross_view={cross_view}: view 0 "
            f"{'should' if mixes else 'should not'} see view 1")


# ----------------------------------------------------------------------------- DiT

def tiny_inputs(config, B=2, T=2, V=2, hw=(4, 6)):
    latent = torch.randn(B, V, config.latent_channels, T, *hw)
    cams = make_cameras(B, T, V, (hw[0] // config.patch_size, hw[1] // config.patch_size))
    text = torch.randn(B, config.text_dim)
    return latent, cams, text


def test_dit_shapes_features_and_layout():
    config = MultiViewDiTConfig(**TINY)
    model = MultiViewDiT(config)
    assert [b.spatial_concat for b in model.blocks] == [False, True, False]
    assert [b.cross_view is not None for b in model.blocks] == [True, False, True]
    latent, cams, text = tiny_inputs(config)
    B, V, C, T, h, w = latent.shape
    captured = {}
    model.blocks[config.repa_layer].register_forward_hook(
        lambda mod, args, out: captured.setdefault("x", out))
    s = torch.rand(B)
    velocity, feats = model(latent, s, text, cams, return_features=True)
    assert velocity.shape == latent.shape
    assert torch.equal(velocity, torch.zeros_like(velocity)), "final layer is zero at init"
    N = V * (h // 2) * (w // 2)
    assert feats.shape == (B, T * N, config.dim)
    assert torch.equal(feats, captured["x"].reshape(B, T * N, config.dim))
    assert torch.equal(model.unpatchify(model.patchify(latent), cams.grid_hw), latent)
    patch = model.patchify(latent)[1, 1, 0, 1 * (w // 2) + 2]    # frame 1, view 0, token (1, 2)
    assert torch.equal(patch.view(2, 2, C), latent[1, 0, :, 1, 2:4, 4:6].permute(1, 2, 0))


def test_dit_action_maps_condition_the_output():
    config = MultiViewDiTConfig(**{**TINY, "action_channels": 3, "depth": 2,
                                   "cross_view_layers": (1,)})
    model = MultiViewDiT(config)
    perturb_zero_inits(model)
    latent, cams, text = tiny_inputs(config)
    B, V, _, T, h, w = latent.shape
    points, grip = torch.randn(B, T, 2, 3), torch.rand(B, T, 2)
    maps = render_action_maps(points, grip, cams, out_hw=(h, w))
    assert maps.shape == (B, V, 3, T, h, w)
    s = torch.rand(B)
    out = model(latent, s, text, cams, action_maps=maps)
    out2 = model(latent, s, text, cams, action_maps=maps + 1.0)
    assert not torch.allclose(out, out2)
    with pytest.raises(ValueError, match="action_maps must have shape"):
        model(latent, s, text, cams)


@pytest.mark.parametrize("rope_backend", ["reference", "cpp"])
def test_dit_rope_backend_rotates_before_sdpa(rope_backend):
    """``rope_backend`` with ``attention_backend="sdpa"`` (Geo-RoPE first, then SDPA) gives the
    reference model's output and gradients."""
    if rope_backend not in paiworld.ops.available_backends("geo_rope_qk", "cpu"):
        pytest.skip(f"{rope_backend} unavailable here")
    ref_model = MultiViewDiT(MultiViewDiTConfig(**{**TINY, "attention_backend": "reference"}))
    perturb_zero_inits(ref_model)
    model = MultiViewDiT(MultiViewDiTConfig(**{**TINY, "attention_backend": "sdpa",
                                               "rope_backend": rope_backend}))
    model.load_state_dict(ref_model.state_dict())
    assert all(b.cross_view.attn.rotate_first for b in model.blocks if b.cross_view)
    latent, cams, text = tiny_inputs(MultiViewDiTConfig(**TINY))
    s = torch.rand(latent.shape[0])
    outs = [m(latent, s, text, cams) for m in (model, ref_model)]
    torch.testing.assert_close(outs[0], outs[1], rtol=1e-4, atol=1e-5)
    outs[0].square().sum().backward()
    outs[1].square().sum().backward()
    for (name, p), q in zip(model.named_parameters(), ref_model.parameters()):
        torch.testing.assert_close(p.grad, q.grad, rtol=1e-3, atol=1e-5,
                                   msg=lambda m, n=name: f"{n}: {m}")
    with pytest.raises(ValueError, match="backend must be one of"):
        MultiViewDiTConfig(**{**TINY, "rope_backend": "sdpa"})


def test_dit_validation():
    with pytest.raises(ValueError, match="cross_view_layers"):
        MultiViewDiTConfig(**{**TINY, "cross_view_layers": (3,)})
    with pytest.raises(ValueError, match="head dim"):
        MultiViewDiTConfig(**{**TINY, "num_heads": 8})
    with pytest.raises(ValueError, match="backend"):
        MultiViewDiTConfig(**{**TINY, "attention_backend": "flash"})
    config = MultiViewDiTConfig(**TINY)
    model = MultiViewDiT(config)
    latent, cams, text = tiny_inputs(config)
    with pytest.raises(ValueError, match="token grid"):
        model(latent, torch.rand(2), text, make_cameras(2, 2, 2, (4, 6)))
    with pytest.raises(ValueError, match="text"):
        model(latent, torch.rand(2), text[:, :2], cams)


def test_gradients_reach_every_parameter():
    config = MultiViewDiTConfig(**{**TINY, "learnable_rope_scale": True})
    model = MultiViewDiT(config)
    repa = Latent3DREPA(config.dim, 5, spatial_anchors=4, temporal_anchors=8,
                        backend=BACKEND)
    perturb_zero_inits(model)
    latent, cams, text = tiny_inputs(config)
    B, V, _, T, h, w = latent.shape
    teacher = torch.randn(B, V, 3, 3, 5, 5)
    gen = torch.Generator().manual_seed(0)
    loss, feats = flow_matching_loss(model, latent, generator=gen, return_features=True,
                                     text=text, cameras=cams)
    loss_repa, _ = repa(feats, teacher, num_frames=T, grid_hw=cams.grid_hw, generator=gen)
    (loss + loss_repa).backward()
    params = list(model.named_parameters()) + [("repa." + n, p) for n, p in repa.named_parameters()]
    missing = [n for n, p in params if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing, f"no gradient reached {missing}"
    assert all(torch.isfinite(p.grad).all() for _, p in params)


# ----------------------------------------------------------------------------- flow matching

def test_flow_matching_target_and_path():
    calls = {}

    def spy(z_s, s, *, bias):
        calls["z_s"], calls["s"] = z_s, s
        return torch.zeros_like(z_s) + bias

    z0 = torch.randn(3, 2, 4, 5, dtype=torch.float64)
    noise = torch.randn_like(z0)
    s = torch.tensor([0.0, 0.25, 1.0], dtype=torch.float64)
    loss = flow_matching_loss(spy, z0, s=s, noise=noise, bias=0.5)
    s_b = s.view(3, 1, 1, 1)
    assert_close("z_s", calls["z_s"], (1 - s_b) * z0 + s_b * noise, atol=1e-15)
    assert torch.equal(calls["z_s"][0], z0[0]) and torch.equal(calls["z_s"][2], noise[2])
    assert_close("loss", loss, ((0.5 - (noise - z0)) ** 2).mean(), atol=1e-14)
    exact = flow_matching_loss(lambda z_s, s: noise - z0, z0, s=s, noise=noise)
    assert exact.item() == 0.0
    a = flow_matching_loss(spy, z0, generator=torch.Generator().manual_seed(3), bias=0.0)
    b = flow_matching_loss(spy, z0, generator=torch.Generator().manual_seed(3), bias=0.0)
    assert torch.equal(a, b)


@pytest.mark.parametrize("num_steps", [1, 4, 7])
def test_euler_sampling_straight_lines(num_steps):
    noise = torch.randn(2, 3, 4, dtype=torch.float64)
    velocity = torch.randn_like(noise)
    seen = []

    def constant(z, s):
        seen.append(s[0].item())
        return velocity

    out = euler_sample(constant, noise, num_steps)
    assert_close("constant velocity", out, noise - velocity, atol=1e-12)
    assert seen == pytest.approx([1 - i / num_steps for i in range(num_steps)])
    # The exact velocity of the straight path to x*: v(z, s) = (z - x*) / s.
    target = torch.randn_like(noise)
    out = euler_sample(lambda z, s: (z - target) / s.view(-1, 1, 1), noise, num_steps)
    assert_close("straight path to a point", out, target, atol=1e-12)


# ----------------------------------------------------------------------------- REPA

def test_align_teacher_constant_and_linear_fields():
    B, V, C = 2, 3, 2
    const = torch.full((B, V, 5, 6, 7, C), 2.5)
    out = align_teacher_features(const, 3, (4, 9))
    assert out.shape == (B, 3 * V * 4 * 9, C)
    assert_close("constant", out, torch.full_like(out, 2.5), atol=1e-6)
    # Linear field on cell centres: f = 100 v + 10 tau + y + x/10 (source pixel units).
    Tt, ht, wt, T, h, w = 8, 8, 4, 4, 4, 8          # time and rows shrink x2, columns grow x2
    tau = torch.arange(Tt, dtype=torch.float64) + 0.5
    y = torch.arange(ht, dtype=torch.float64) + 0.5
    x = torch.arange(wt, dtype=torch.float64) + 0.5
    v = torch.arange(V, dtype=torch.float64)
    field = (100 * v[:, None, None, None] + 10 * tau[None, :, None, None]
             + y[None, None, :, None] + x[None, None, None, :] / 10)
    feats = field[None, ..., None].expand(B, V, Tt, ht, wt, C).contiguous()
    out = align_teacher_features(feats, T, (h, w)).view(B, T, V, h, w, C)
    tau_t = (torch.arange(T, dtype=torch.float64) + 0.5) * Tt / T
    y_t = (torch.arange(h, dtype=torch.float64) + 0.5) * ht / h
    x_t = (torch.arange(w, dtype=torch.float64) + 0.5) * wt / w
    expected = (100 * v[None, :, None, None] + 10 * tau_t[:, None, None, None]
                + y_t[None, None, :, None] + x_t[None, None, None, :] / 10)
    interior = slice(1, w - 1)           # linear interpolation clamps at the two border cells
    assert_close("linear field, token order (t, v, row, col)", out[..., interior, 0],
                 expected[None, ..., interior].expand(B, -1, -1, -1, -1), atol=1e-10)


def test_repa_projector_shapes_and_views_apart():
    B, T, V, hw, C = 2, 3, 2, (2, 3), 16
    proj = REPAProjector(C, 5, hidden_dim=8)
    feats = torch.randn(B, T * V * 6, C)
    out = proj(feats, num_frames=T, grid_hw=hw)
    assert out.shape == (B, T * V * 6, 5)
    bumped = feats.view(B, T, V, 6, C).clone()
    bumped[:, :, 1] += 1.0
    out2 = proj(bumped.view(B, -1, C), num_frames=T, grid_hw=hw).view(B, T, V, 6, 5)
    assert torch.equal(out2[:, :, 0], out.view(B, T, V, 6, 5)[:, :, 0])
    assert not torch.allclose(out2[:, :, 1], out.view(B, T, V, 6, 5)[:, :, 1])
    with pytest.raises(ValueError, match="not a multiple"):
        proj(feats[:, 1:], num_frames=T, grid_hw=hw)


def test_latent_3d_repa_weighted_and_teacher_frozen():
    B, T, V, hw, C = 2, 2, 2, (2, 3), 16
    repa = Latent3DREPA(C, 4, spatial_anchors=5, temporal_anchors=9, backend=BACKEND)
    feats = torch.randn(B, T * V * 6, C, requires_grad=True)
    teacher = torch.randn(B, V, 4, 4, 6, 4, requires_grad=True)
    loss, parts = repa(feats, teacher, num_frames=T, grid_hw=hw,
                       generator=torch.Generator().manual_seed(1))
    assert_close("0.5 (spatial + temporal)", loss, 0.5 * (parts["spatial"] + parts["temporal"]),
                 atol=1e-7)
    expected, _ = ops.latent_3d_repa_loss(
        repa.projector(feats, num_frames=T, grid_hw=hw),
        align_teacher_features(teacher.detach(), T, hw), num_frames=T, spatial_anchors=5,
        temporal_anchors=9, generator=torch.Generator().manual_seed(1), backend=BACKEND)
    assert_close("loss vs ops.latent_3d_repa_loss", loss, 0.5 * expected, atol=1e-7)
    loss.backward()
    assert teacher.grad is None, "the teacher must get no gradient"
    assert feats.grad is not None and feats.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="views"):
        repa(feats, teacher[:, :1], num_frames=T, grid_hw=hw)


@pytest.mark.parametrize("features_dtype,teacher_dtype,expected", [
    pytest.param(torch.bfloat16, torch.float32, torch.bfloat16, id="bf16-features"),
    pytest.param(torch.float32, torch.float32, torch.float32, id="fp32-features"),
    pytest.param(torch.float32, torch.bfloat16, torch.bfloat16, id="bf16-teacher"),
])
def test_latent_3d_repa_teacher_in_the_projected_dtype(monkeypatch, features_dtype,
                                                       teacher_dtype, expected):
    """16-bit projected features (as autocast gives) take the teacher in their dtype; float32
    ones leave it as given."""
    B, T, V, hw, C = 1, 2, 2, (2, 3), 16
    repa = Latent3DREPA(C, 4, spatial_anchors=5, temporal_anchors=9, backend=BACKEND)
    repa.to(features_dtype)
    seen = {}
    real = ops.latent_3d_repa_loss

    def spy(projected, teacher, **kwargs):
        seen["projected"], seen["teacher"] = projected.dtype, teacher.dtype
        return real(projected, teacher, **kwargs)

    monkeypatch.setattr(ops, "latent_3d_repa_loss", spy)
    feats = torch.randn(B, T * V * 6, C, dtype=features_dtype)
    teacher = torch.randn(B, V, T, *hw, 4, dtype=teacher_dtype)
    loss, _ = repa(feats, teacher, num_frames=T, grid_hw=hw)
    assert seen == {"projected": features_dtype, "teacher": expected}, seen
    assert torch.isfinite(loss)


# ----------------------------------------------------------------------------- action maps

def test_action_map_optical_axis_hits_principal_point():
    B, T, V, hw = 1, 3, 2, (6, 8)
    cams = make_cameras(B, T, V, hw, dtype=torch.float64)
    K = cams.K.clone()
    K[..., 0, 2], K[..., 1, 2] = 3.5, 2.5                     # centre of pixel (row 2, col 3)
    cams = Cameras(K, cams.R, cams.t, hw)
    # A point 2 m along view v's optical axis at every frame: x_world = R^T (2 e_z - t).
    v = 1
    R, t = cams.R[:, :, v], cams.t[:, :, v]
    x_cam = torch.tensor([0.0, 0.0, 2.0], dtype=torch.float64) - t
    point = (x_cam.unsqueeze(-2) @ R).squeeze(-2)              # (B, T, 3)
    behind = (torch.tensor([0.0, 0.0, -2.0], dtype=torch.float64) - t).unsqueeze(-2) @ R
    points = torch.stack([point, behind.squeeze(-2)], dim=2)   # (B, T, 2, 3)
    grip = torch.tensor([0.7, 0.3], dtype=torch.float64).expand(B, T, 2)
    maps = render_action_maps(points, grip, cams, sigma=1.0)
    assert maps.shape == (B, V, 3, T, *hw)
    heat = maps[0, v, 0]                                      # (T, h, w)
    for f in range(T):
        flat = int(heat[f].argmax())
        assert divmod(flat, hw[1]) == (2, 3), f"frame {f}: peak at {divmod(flat, hw[1])}"
        assert heat[f, 2, 3].item() == pytest.approx(1.0, abs=1e-12)
        assert heat[f, 2, 4].item() == pytest.approx(math.exp(-0.5), abs=1e-12)
    assert torch.equal(maps[0, v, 1], torch.zeros_like(heat)), "behind the camera: no splat"
    assert_close("gripper channel", maps[0, v, 2], 0.7 * heat, atol=1e-12)
    uv, depth = cams.project(points)
    assert_close("projection", uv[0, :, v, 0], torch.tensor([3.5, 2.5],
                                                            dtype=torch.float64).expand(T, 2),
                 atol=1e-12)
    assert_close("depth", depth[0, :, v, 0], torch.full((T,), 2.0, dtype=torch.float64),
                 atol=1e-12)
    # On a 2x grid the principal point scales to (7, 5): between pixel centres 6.5 and 7.5.
    big = render_action_maps(points, grip, cams, sigma=2.0, out_hw=(12, 16))[0, v, 0, 0]
    assert big[4:6, 6:8].min().item() == pytest.approx(big.max().item(), abs=1e-12)
    nan_points = points.clone()
    nan_points[0, 0, 0, 0] = float("nan")
    assert torch.isnan(render_action_maps(nan_points, grip, cams)[0, :, 0, 0]).all()


# ----------------------------------------------------------------------------- argument checks

def _singular_at(K: torch.Tensor, index, row: int | None = None) -> torch.Tensor:
    """``K`` with the matrix at ``index`` made singular: ``row`` zeroed, or all of it."""
    K = K.clone()
    if row is None:
        K[index] = 0.0
    else:
        K[index][row] = 0.0
    return K


@pytest.mark.parametrize("name,build", [
    pytest.param("K", lambda c: Cameras(_singular_at(c.K, (0, 1, 2), row=0), c.R, c.t, (2, 3)),
                 id="K-zero-focal-row"),
    pytest.param("K", lambda c: Cameras(_singular_at(c.K, (0, 1, 2), row=2), c.R, c.t, (2, 3)),
                 id="K-zero-homogeneous-row"),
    pytest.param("K_img", lambda c: Cameras.from_image_intrinsics(
        _singular_at(c.K, (0, 1, 2)), (8, 12), c.R, c.t, (2, 3)), id="K_img-zero-matrix"),
])
def test_cameras_reject_singular_intrinsics(name, build):
    cams = make_cameras(1, 2, 3, (2, 3), dtype=torch.float64)
    with pytest.raises(ValueError, match=rf"^{name} is singular at \(b, t, v\) = \(0, 1, 2\)"):
        build(cams)
    # NaN is not singular: NaN intrinsics give NaN rays of that view only.
    K = cams.K.clone()
    K[0, 1, 2, 0, 0] = float("nan")
    rays = Cameras(K, cams.R, cams.t, (2, 3)).rays().view(1, 2, 3, 6, 3)
    assert torch.isnan(rays[0, 1, 2]).all() and torch.isfinite(rays[0, :, :2]).all()


def _channel_case(module: str):
    """Call ``module`` with 16-channel inputs where 32 are due (or a 4-wide cond of 8)."""
    hw, cams = (2, 2), make_cameras(1, 2, 3, (2, 2))
    cond, x, x16 = torch.randn(1, 8), torch.randn(1, 2, 3, 4, 32), torch.randn(1, 2, 3, 4, 16)
    if module == "spatial_concat":
        return SpatialConcatAttention(32, 2, backend=BACKEND)(x16, cams)
    if module == "temporal":
        return TemporalAttention(32, 2, backend=BACKEND)(torch.randn(3, 2, 4, 16), hw)
    if module in ("cross_view", "cross_view-cond"):
        layer = CrossViewAttention(32, 2, 8, backend=BACKEND)
        return layer(x16, cond, cams) if module == "cross_view" else layer(x, cond[:, :4], cams)
    if module in ("block", "block-cond"):
        block = MultiViewDiTBlock(32, 2, 8, cross_view=True, backend=BACKEND)
        return block(x16, cond, cams) if module == "block" else block(x, cond[:, :4], cams)
    if module == "dit":
        config = MultiViewDiTConfig(**TINY)
        latent, cams, text = tiny_inputs(config)
        return MultiViewDiT(config)(latent.repeat(1, 1, 2, 1, 1, 1), torch.rand(2), text, cams)
    feats = torch.randn(1, 2 * 3 * 4, 8)
    if module == "repa_projector":
        return REPAProjector(16, 5)(feats, num_frames=2, grid_hw=hw)
    teacher = torch.randn(1, 3, 2, 2, 2, 5)
    return Latent3DREPA(16, 5, backend=BACKEND)(feats, teacher, num_frames=2, grid_hw=hw)


@pytest.mark.parametrize("module,match", [
    pytest.param("spatial_concat", r"^x must have 32 channels \(the module's dim\), got 16$",
                 id="spatial_concat-x"),
    pytest.param("temporal", r"^x must have 32 channels \(the module's dim\), got 16$",
                 id="temporal-x"),
    pytest.param("cross_view", r"^x must have 32 channels \(the module's dim\), got 16$",
                 id="cross_view-x"),
    pytest.param("cross_view-cond", r"^cond must have shape \(B, cond_dim\) = \(1, 8\)",
                 id="cross_view-cond"),
    pytest.param("block", r"^x must have 32 channels \(the module's dim\), got 16$",
                 id="block-x"),
    pytest.param("block-cond", r"^cond must have shape \(B, cond_dim\) = \(1, 8\)",
                 id="block-cond"),
    pytest.param("dit", r"^latent must have 3 channels \(config.latent_channels\), got 6$",
                 id="dit-latent"),
    pytest.param("repa_projector", r"^features must have 16 channels \(the projector's "
                 r"model_dim\), got 8$", id="repa_projector-features"),
    pytest.param("latent_3d_repa", r"^features must have 16 channels \(the projector's "
                 r"model_dim\), got 8$", id="latent_3d_repa-features"),
])
def test_wrong_channel_count_names_the_argument(module, match):
    with pytest.raises(ValueError, match=match):
        _channel_case(module)


_REPA_ARGS = dict(model_dim=16, teacher_dim=4, spatial_anchors=4, temporal_anchors=8,
                  backend=BACKEND)


@pytest.mark.parametrize("changed,error,match", [
    pytest.param(dict(backend="cudnn"), ValueError, r"^backend must be one of \('auto', "
                 r"'triton', 'cpp', 'reference'\) for relation_loss, got 'cudnn'$",
                 id="backend-unknown"),
    pytest.param(dict(backend="sdpa"), ValueError, "^backend", id="backend-attention-only"),
    pytest.param(dict(backend=None), TypeError, "^backend", id="backend-not-str"),
    pytest.param(dict(spatial_anchors=0), ValueError, "^spatial_anchors", id="spatial-zero"),
    pytest.param(dict(spatial_anchors=-3), ValueError, "^spatial_anchors", id="spatial-neg"),
    pytest.param(dict(spatial_anchors=2.0), TypeError, "^spatial_anchors", id="spatial-float"),
    pytest.param(dict(temporal_anchors=0), ValueError, "^temporal_anchors", id="temporal-zero"),
    pytest.param(dict(temporal_anchors=True), TypeError, "^temporal_anchors",
                 id="temporal-bool"),
    pytest.param(dict(weight=-0.5), ValueError, "^weight", id="weight-negative"),
    pytest.param(dict(weight=float("nan")), ValueError, "^weight", id="weight-nan"),
    pytest.param(dict(weight="0.5"), TypeError, "^weight", id="weight-str"),
    pytest.param(dict(beta=-1.0), ValueError, "^beta", id="beta-negative"),
    pytest.param(dict(model_dim=0), ValueError, "^model_dim", id="model_dim-zero"),
    pytest.param(dict(teacher_dim=0), ValueError, "^teacher_dim", id="teacher_dim-zero"),
    pytest.param(dict(hidden_dim=0), ValueError, "^hidden_dim", id="hidden_dim-zero"),
])
def test_latent_3d_repa_rejects_bad_arguments_at_construction(changed, error, match):
    with pytest.raises(error, match=match):
        Latent3DREPA(**{**_REPA_ARGS, **changed})


def _action_maps_out_hw():
    cams = make_cameras(1, 2, 2, (2, 2))
    render_action_maps(torch.randn(1, 2, 1, 3), torch.rand(1, 2, 1), cams, out_hw=(0, 4))


@pytest.mark.parametrize("build,error,match", [
    pytest.param(lambda: SpatialConcatAttention(32, 0), ValueError, "^num_heads",
                 id="spatial_concat-num_heads-zero"),
    pytest.param(lambda: SpatialConcatAttention(32, 2.0), TypeError, "^num_heads",
                 id="spatial_concat-num_heads-float"),
    pytest.param(lambda: SpatialConcatAttention(0, 4), ValueError, "^dim must be",
                 id="spatial_concat-dim-zero"),
    pytest.param(lambda: SpatialConcatAttention(24, 4), ValueError, r"^dim / num_heads = 6",
                 id="spatial_concat-head_dim-6"),
    pytest.param(lambda: TemporalAttention(24, 4), ValueError, r"^dim / num_heads = 6",
                 id="temporal-head_dim-6"),
    pytest.param(lambda: TemporalAttention(16, 4), ValueError, r"^dim / num_heads = 4",
                 id="temporal-head_dim-4"),
    pytest.param(lambda: TemporalAttention(1024, 2), ValueError, r"^dim / num_heads = 512",
                 id="temporal-head_dim-512"),
    pytest.param(lambda: TemporalAttention(32, 2, rope_theta=0.0), ValueError, "^rope_theta",
                 id="temporal-rope_theta"),
    pytest.param(lambda: CrossViewAttention(32, 2, 0), ValueError, "^cond_dim",
                 id="cross_view-cond_dim"),
    pytest.param(lambda: MultiViewDiTBlock(32, 2, -1), ValueError, "^cond_dim",
                 id="block-cond_dim"),
    pytest.param(lambda: MultiViewDiTBlock(32, 2, 8, mlp_ratio=0.0), ValueError, "^mlp_ratio",
                 id="block-mlp_ratio-zero"),
    pytest.param(lambda: MultiViewDiTBlock(32, 2, 8, mlp_ratio="4"), TypeError, "^mlp_ratio",
                 id="block-mlp_ratio-str"),
    pytest.param(lambda: MultiViewDiTConfig(**{**TINY, "rope_theta": 0.0}), ValueError,
                 "^rope_theta", id="config-rope_theta"),
    pytest.param(lambda: MultiViewDiTConfig(**{**TINY, "mlp_ratio": "2"}), TypeError,
                 "^mlp_ratio", id="config-mlp_ratio-str"),
    pytest.param(lambda: MultiViewDiTConfig(**{**TINY, "mlp_ratio": 0.01}), ValueError,
                 "^mlp_ratio", id="config-mlp_ratio-no-hidden-width"),
    pytest.param(lambda: MultiViewDiTConfig(**{**TINY, "spatial_concat_period": True}),
                 ValueError, "^spatial_concat_period", id="config-spatial_concat_period-bool"),
    pytest.param(lambda: MultiViewDiTConfig(**{**TINY, "repa_layer": True}), ValueError,
                 "^repa_layer", id="config-repa_layer-bool"),
    pytest.param(lambda: MultiViewDiTConfig(**{**TINY, "action_channels": True}), ValueError,
                 "^action_channels", id="config-action_channels-bool"),
    pytest.param(lambda: MultiViewDiTConfig(**{**TINY, "cross_view_layers": 1}), TypeError,
                 "^cross_view_layers", id="config-cross_view_layers-int"),
    pytest.param(lambda: MultiViewDiTConfig(**{**TINY, "cross_view_layers": (True,)}),
                 ValueError, "^cross_view_layers", id="config-cross_view_layers-bool"),
    pytest.param(lambda: REPAProjector(8, 4, kernel_size=3.0), TypeError, "^kernel_size",
                 id="repa_projector-kernel_size-float"),
    pytest.param(lambda: REPAProjector(8, 4, kernel_size=-1), ValueError, "^kernel_size",
                 id="repa_projector-kernel_size-negative"),
    pytest.param(lambda: timestep_embedding(torch.rand(2), 0), ValueError, "^dim",
                 id="timestep_embedding-dim-zero"),
    pytest.param(_action_maps_out_hw, ValueError, "^out_hw", id="render_action_maps-out_hw"),
    pytest.param(lambda: flow_matching_loss(lambda z, s: z, torch.randn(2, 3), s=[0.1, 0.2]),
                 TypeError, "^s must be", id="flow_matching_loss-s-list"),
])
def test_constructors_and_functions_reject_bad_arguments(build, error, match):
    with pytest.raises(error, match=match):
        build()
