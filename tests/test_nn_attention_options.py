"""The attention modules' options for multi-view world-model code: view masks, causal frames,
flat multi-view concatenation, GQA heads, fused or separate q/k/v projections with or without
bias, conditioning per frame; each checked by what must (not) change in the output, on the CPU
backends that take masks and GQA."""
from __future__ import annotations

import pytest
import torch

from paiworld.nn import (CrossViewAttention, MultiViewDiT, MultiViewDiTBlock,
                         MultiViewDiTConfig, SpatialConcatAttention, TemporalAttention)
from paiworld.nn.layers import QKVProjection
from tests.test_nn import TINY, make_cameras, perturb_zero_inits, tiny_inputs
from tests.utils import assert_close

BACKENDS = ["reference", "sdpa"]


@pytest.mark.parametrize("backend", BACKENDS)
def test_causal_frames_ignore_later_frames(backend):
    """causal=True: changing the last frame leaves every earlier frame's output as it was;
    causal=False: it does not."""
    N, T, hw, C = 2, 3, (2, 3), 32
    x = torch.randn(N, T, 6, C, dtype=torch.float64)
    later = x.clone()
    later[:, -1] += 1.0
    for causal in (True, False):
        attn = TemporalAttention(C, 4, causal=causal, backend=backend).double()
        a, b = attn(x, hw), attn(later, hw)
        same = torch.allclose(a[:, :-1], b[:, :-1], atol=1e-12, rtol=0)
        assert same == causal, f"causal={causal}: earlier frames changed: {not same}"


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("per_sample", [False, True], ids=["shared", "per-sample"])
def test_view_mask_keeps_views_apart(backend, per_sample):
    """View 0 attends to itself only: perturbing views 1 and 2 leaves its output unchanged,
    while view 1 (which sees view 2) changes; an absent view (row and column False) gives a
    zero attention output."""
    B, T, V, hw, C = 2, 2, 3, (2, 3), 32
    attn = SpatialConcatAttention(C, 4, backend=backend).double()
    cams = make_cameras(B, T, V, hw, dtype=torch.float64)
    mask = torch.tensor([[True, False, False], [False, True, True], [False, True, True]])
    if per_sample:
        mask = mask.expand(B, V, V).clone()
        mask[1, 0] = True  # sample 1: view 0 sees every view
    x = torch.randn(B, T, V, 6, C, dtype=torch.float64)
    bumped = x.clone()
    bumped[:, :, 2] += 1.0
    a, b = attn(x, cams, mask), attn(bumped, cams, mask)
    view0_same = torch.allclose(a[:, :, 0], b[:, :, 0], atol=1e-12, rtol=0)
    if per_sample:
        assert torch.allclose(a[0, :, 0], b[0, :, 0], atol=1e-12, rtol=0), "sample 0, view 0"
        assert not torch.allclose(a[1, :, 0], b[1, :, 0]), "sample 1's view 0 sees view 2"
    else:
        assert view0_same, "view 0 must not see views 1 and 2"
    assert not torch.allclose(a[:, :, 1], b[:, :, 1]), "view 1 sees view 2"
    absent = torch.tensor([[True, True, False], [True, True, False], [False, False, False]])
    out = attn(x, cams, absent)
    assert_close("absent view", out[:, :, 2], attn.proj.bias.expand_as(out[:, :, 2]), atol=1e-12)


def test_cross_view_attention_passes_the_view_mask():
    B, T, V, hw, C = 1, 2, 2, (2, 2), 32
    layer = CrossViewAttention(C, 4, 8, backend="sdpa")
    torch.nn.init.normal_(layer.modulation.linear.weight)
    cams = make_cameras(B, T, V, hw)
    x, cond = torch.randn(B, T, V, 4, C), torch.randn(B, 8)
    eye = torch.eye(V, dtype=torch.bool)
    own = layer(x, cond, cams, eye)
    bumped = x.clone()
    # Noise, not a constant: the layer's norm removes a constant added to every channel.
    bumped[:, :, 1] += torch.randn_like(bumped[:, :, 1])
    assert_close("view 0 with its own view only", layer(bumped, cond, cams, eye)[:, :, 0],
                 own[:, :, 0], atol=1e-6)
    assert not torch.allclose(layer(bumped, cond, cams)[:, :, 0], layer(x, cond, cams)[:, :, 0])


@pytest.mark.parametrize("bad,error,match", [
    pytest.param(torch.ones(3, 3), ValueError, r"^view_mask must be bool of shape \(V, V\)",
                 id="not-bool"),
    pytest.param(torch.ones(2, 2, dtype=torch.bool), ValueError, r"= \(3, 3\)", id="wrong-V"),
    pytest.param([[True]], TypeError, "^view_mask must be a torch.Tensor", id="list"),
])
def test_bad_view_masks(bad, error, match):
    attn = SpatialConcatAttention(32, 4, backend="reference")
    with pytest.raises(error, match=match):
        attn(torch.randn(1, 1, 3, 4, 32), make_cameras(1, 1, 3, (2, 2)), bad)


@pytest.mark.parametrize("kv_heads", [4, 2, 1], ids=["mha", "gqa2", "mqa"])
def test_fused_and_separate_projections_agree(kv_heads):
    """The fused linear's rows are q, then k, then v: split into the three separate
    projections, they give the same q, k, v."""
    fused = QKVProjection(32, 4, num_kv_heads=kv_heads)
    separate = QKVProjection(32, 4, num_kv_heads=kv_heads, fused=False)
    with torch.no_grad():
        parts = zip(fused.qkv.weight.split(fused.widths), fused.qkv.bias.split(fused.widths))
        for proj, (weight, bias) in zip((separate.q_proj, separate.k_proj, separate.v_proj),
                                        parts):
            proj.weight.copy_(weight)
            proj.bias.copy_(bias)
    x = torch.randn(2, 5, 32)
    for name, a, b in zip("qkv", fused(x), separate(x)):
        assert a.shape == b.shape == ((2, 5, 4, 8) if name == "q" else (2, 5, kv_heads, 8))
        assert_close(name, a, b, atol=1e-6)
    no_bias = QKVProjection(32, 4, fused=False, bias=False)
    assert all(p.bias is None for p in (no_bias.q_proj, no_bias.k_proj, no_bias.v_proj))


@pytest.mark.parametrize("module", ["spatial", "spatial-rotate-first", "temporal"])
def test_gqa_equals_repeated_kv_heads(module):
    """A GQA layer equals the multi-head layer whose k and v projections repeat each kv head
    for its query heads."""
    C, H, H_kv = 32, 4, 2
    kwargs = dict(learnable_rope_scale=True) if module == "spatial-rotate-first" else {}
    cls = TemporalAttention if module == "temporal" else SpatialConcatAttention
    gqa = cls(C, H, num_kv_heads=H_kv, fused_qkv=False, backend="sdpa", **kwargs).double()
    mha = cls(C, H, fused_qkv=False, backend="reference", **kwargs).double()
    state = gqa.state_dict()
    for name in ("k_proj", "v_proj"):
        for part in ("weight", "bias"):
            t = state[f"qkv.{name}.{part}"]
            state[f"qkv.{name}.{part}"] = t.view(H_kv, C // H, *t.shape[1:]).repeat_interleave(
                H // H_kv, dim=0).reshape(C, *t.shape[1:])
    mha.load_state_dict(state)
    if module == "temporal":
        x = torch.randn(2, 2, 6, C, dtype=torch.float64)
        got, want = gqa(x, (2, 3)), mha(x, (2, 3))
    else:
        cams = make_cameras(1, 2, 3, (2, 2), dtype=torch.float64)
        x = torch.randn(1, 2, 3, 4, C, dtype=torch.float64)
        got, want = gqa(x, cams), mha(x, cams)
    assert_close("GQA vs repeated heads", got, want, atol=1e-10)


def test_bad_head_options():
    with pytest.raises(ValueError, match="^num_kv_heads=3 must divide num_heads=4"):
        QKVProjection(32, 4, num_kv_heads=3)
    with pytest.raises(ValueError, match="^num_kv_heads must be >= 1"):
        TemporalAttention(32, 4, num_kv_heads=0)
    with pytest.raises(TypeError, match="^fused must be a bool"):
        QKVProjection(32, 4, fused=1)
    with pytest.raises(TypeError, match="^causal must be a bool"):
        TemporalAttention(32, 4, causal="yes")


def test_cross_view_attention_conditioned_per_frame():
    """cond (B, T, cond_dim): frame t is modulated by cond[:, t] alone; equal rows give the
    per-sample result."""
    B, T, V, hw, C = 2, 3, 2, (2, 2), 32
    layer = CrossViewAttention(C, 4, 8, backend="reference").double()
    perturb_zero_inits(layer)
    cams = make_cameras(B, T, V, hw, dtype=torch.float64)
    x = torch.randn(B, T, V, 4, C, dtype=torch.float64)
    cond = torch.randn(B, 8, dtype=torch.float64)
    per_frame = cond[:, None].expand(B, T, 8).clone()
    assert_close("equal frames", layer(x, per_frame, cams), layer(x, cond, cams), atol=1e-12)
    changed = per_frame.clone()
    changed[:, 1] += 1.0
    a, b = layer(x, per_frame, cams), layer(x, changed, cams)
    assert_close("other frames", b[:, [0, 2]], a[:, [0, 2]], atol=1e-12)
    assert not torch.allclose(b[:, 1], a[:, 1])
    with pytest.raises(ValueError, match=r"or \(B, T, cond_dim\) = \(2, 3, 8\)"):
        layer(x, per_frame[:, :2], cams)


def test_dit_takes_flow_time_per_frame():
    config = MultiViewDiTConfig(**TINY)
    model = MultiViewDiT(config).double()
    perturb_zero_inits(model)
    latent, cams, text = tiny_inputs(config)
    latent, text = latent.double(), text.double()
    B, T = latent.shape[0], latent.shape[3]
    s = torch.rand(B, dtype=torch.float64)
    same = model(latent, s[:, None].expand(B, T), text, cams)
    assert_close("equal per-frame times", same, model(latent, s, text, cams), atol=1e-10)
    differ = model(latent, torch.rand(B, T, dtype=torch.float64), text, cams)
    assert differ.shape == same.shape and not torch.allclose(differ, same)
    with pytest.raises(ValueError, match=r"^s must have shape \(B,\) = \(2,\) or, per frame"):
        model(latent, torch.rand(B, T + 1), text, cams)


def test_dit_config_reaches_every_attention_layer():
    """GQA, separate bias-free projections and causal frames from the config; a view mask
    through the forward."""
    config = MultiViewDiTConfig(**{**TINY, "num_heads": 4, "num_kv_heads": 2,
                                   "fused_qkv": False, "qkv_bias": False,
                                   "causal_frames": True, "attention_backend": "sdpa"})
    model = MultiViewDiT(config)
    perturb_zero_inits(model)
    projections = [m for m in model.modules() if isinstance(m, QKVProjection)]
    assert projections and all(p.num_kv_heads == 2 and not p.fused and p.k_proj.bias is None
                               for p in projections)
    temporal = [m for m in model.modules() if isinstance(m, TemporalAttention)]
    assert temporal and all(m.causal for m in temporal)
    latent, cams, text = tiny_inputs(config)
    s = torch.rand(latent.shape[0])
    eye = torch.eye(latent.shape[1], dtype=torch.bool)
    out = model(latent, s, text, cams, view_mask=eye)
    assert out.shape == latent.shape and not torch.allclose(out, model(latent, s, text, cams))
    with pytest.raises(ValueError, match="^num_kv_heads=3 must divide num_heads=4"):
        MultiViewDiTConfig(**{**TINY, "num_heads": 4, "num_kv_heads": 3})
    with pytest.raises(TypeError, match="^causal_frames must be a bool"):
        MultiViewDiTConfig(**{**TINY, "causal_frames": 1})



# ----------------------------------------------------------------------------- flat views

def test_flat_views_attend_across_views_with_shared_positions():
    """flat_views: the temporal attention over every view's tokens equals one attention over
    the concatenated sequence whose views repeat the (t, row, col) positions; view 0 then
    sees view 1 (per-view temporal attention does not), and with one view it is the
    per-view attention."""
    B, T, V, hw, C = 1, 2, 2, (2, 2), 32
    cams = make_cameras(B, T, V, hw, dtype=torch.float64)
    x = torch.randn(B, T, V, 4, C, dtype=torch.float64)
    bumped = x.clone()
    bumped[:, :, 1] += torch.randn_like(bumped[:, :, 1])
    cond = torch.randn(B, 16, dtype=torch.float64)
    flat = MultiViewDiTBlock(C, 2, 16, flat_views=True, backend="reference").double()
    perturb_zero_inits(flat)
    per_view = MultiViewDiTBlock(C, 2, 16, backend="reference").double()
    per_view.load_state_dict(flat.state_dict())
    assert not torch.allclose(flat(x, cond, cams)[:, :, 0], flat(bumped, cond, cams)[:, :, 0])
    assert_close("per-view block ignores view 1", per_view(bumped, cond, cams)[:, :, 0],
                 per_view(x, cond, cams)[:, :, 0], atol=1e-12)
    one = make_cameras(B, T, 1, hw, dtype=torch.float64)
    assert_close("one view", flat(x[:, :, :1], cond, one), per_view(x[:, :, :1], cond, one),
                 atol=1e-12)
    rope = flat.attn.rope
    angles = rope.angles(T, hw, num_views=V, dtype=torch.float64).view(T, V, 4, -1)
    single = rope.angles(T, hw, dtype=torch.float64).view(T, 4, -1)
    for v in range(V):
        assert_close(f"view {v}'s positions", angles[:, v], single, atol=0)


def test_flat_views_dit_embeds_views_and_keeps_causal_frames():
    """The learned view embedding tells identical views apart; causal frames stay causal
    over the flat sequence; too many views or a non-bool flag are clear errors."""
    config = MultiViewDiTConfig(**{**TINY, "flat_views": True, "cross_view_layers": (),
                                   "spatial_concat_period": 0, "causal_frames": True,
                                   "max_views": 3})
    model = MultiViewDiT(config).double()
    perturb_zero_inits(model)
    latent, cams, text = tiny_inputs(config, T=3)
    latent, text = latent.double(), text.double()
    latent[:, 1] = latent[:, 0]
    s = torch.rand(latent.shape[0], dtype=torch.float64)
    out = model(latent, s, text, cams)
    assert not torch.allclose(out[:, 0], out[:, 1]), "identical views must differ by embedding"
    later = latent.clone()
    later[:, :, :, -1] += 1.0
    assert_close("earlier frames", model(later, s, text, cams)[:, :, :, :-1],
                 out[:, :, :, :-1], atol=1e-10)
    with pytest.raises(ValueError, match=r"V=4 views, more than config.max_views=3"):
        latent4, cams4, text4 = tiny_inputs(config, V=4)
        model(latent4.double(), s, text4.double(), cams4)
    with pytest.raises(TypeError, match="^flat_views must be a bool"):
        MultiViewDiTConfig(**{**TINY, "flat_views": 1})
    with pytest.raises(ValueError, match="^max_views must be a positive int"):
        MultiViewDiTConfig(**{**TINY, "max_views": 0})
