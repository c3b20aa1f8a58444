"""Group masks, causal groups and GQA of ``ops.cross_view_attention`` on every backend: the
float64 reference against an independent masked SDPA, every backend against the reference by
flash-attn's rule (outputs and gradients, with Geo-RoPE; on the triton backend with block pairs
skipped, fully allowed and partly masked, and groups that do not align with the tiles),
queries with no key, ``torch.compile``, and clear errors for bad masks and head counts."""
from __future__ import annotations

import functools
import importlib

import pytest
import torch
import torch.nn.functional as F

from paiworld import ops, reference
from tests.utils import DEVICE, assert_close, assert_flash_close, random_geometry

F64 = torch.float64


def _backends():
    return [pytest.param(b, marks=pytest.mark.skipif(
        b not in ops.available_backends("cross_view_attention", DEVICE),
        reason=f"{b} backend unavailable on {DEVICE}")) for b in ("triton", "sdpa", "cpp")]


def _tokens(B, S, H, H_kv, D, dtype):
    shapes = ((B, S, H, D), (B, S, H_kv, D), (B, S, H_kv, D))
    return [torch.randn(s, device=DEVICE, dtype=dtype, requires_grad=True) for s in shapes]


def _group_mask(B, G, *, batched, empty_row):
    mask = torch.rand((B, G, G) if batched else (G, G), device=DEVICE) < 0.5
    if empty_row:
        mask[..., G - 1, :] = False  # the last group's queries see no key
    return mask


# (B, S, H, H_kv, D, V, group_size, mask kind, causal): V = 1, 3, 5; GQA 1, 2, 8; groups of one
# view, of several views, one group; a batched mask; an empty query group.
CASES = [
    pytest.param(2, 12, 2, 2, 16, 3, 4, "shared", False, id="V3-views-mask"),
    pytest.param(1, 15, 4, 2, 32, 5, 3, "batched-empty", False, id="V5-gqa2-empty-group"),
    pytest.param(2, 16, 8, 1, 16, 1, 4, None, True, id="V1-mqa8-causal"),
    pytest.param(1, 18, 4, 4, 32, 3, 6, "shared", True, id="V3-mask-and-causal"),
    pytest.param(2, 10, 4, 2, 16, 2, 10, "shared", False, id="one-group-gqa2"),
    pytest.param(1, 12, 4, 1, 16, 3, None, None, False, id="gqa4-no-mask"),
    pytest.param(1, 12, 4, 2, 256, 3, 4, "shared", False, id="D256-gqa2-q-rotated-first"),
    # Wider than the tiles (32 and 64 rows under the interpreter): whole block pairs skipped
    # and fully allowed, groups of 24 cutting tiles, an empty group.
    pytest.param(1, 160, 2, 1, 16, 1, 32, None, True, id="causal-blocks-skipped",
                 marks=pytest.mark.slow),
    pytest.param(1, 120, 4, 2, 32, 5, 24, "batched-empty", False, id="L24-gqa2-empty-group",
                 marks=pytest.mark.slow),
    # Groups wider than every K tile (the kernels' two-column mask lookup), cutting tiles.
    pytest.param(1, 240, 2, 2, 16, 3, 80, "shared", True, id="L80-wide-groups-cut-tiles",
                 marks=pytest.mark.slow),
]


def _mask(kind, B, S, group_size):
    if kind is None:
        return None
    G = S // group_size
    return _group_mask(B, G, batched=kind.startswith("batched"), empty_row="empty" in kind)


def _independent(q, k, v, geo, V, group_size, group_mask, causal):
    """Masked attention written with PyTorch's SDPA in float64 (math path), kv heads repeated,
    empty rows set to zero by hand."""
    q, k = reference.geo_rope_qk(q, k, *geo, num_views=V)
    per_kv = q.shape[2] // k.shape[2]
    qh = q.transpose(1, 2)
    kh, vh = (x.transpose(1, 2).repeat_interleave(per_kv, dim=1) for x in (k, v))
    S = q.shape[1]
    if group_size is None:
        return F.scaled_dot_product_attention(qh, kh, vh).transpose(1, 2)
    G = S // group_size
    gi = torch.arange(S, device=q.device) // group_size
    allowed = torch.ones(q.shape[0], S, S, dtype=torch.bool, device=q.device)
    if group_mask is not None:
        gm = group_mask if group_mask.dim() == 3 else group_mask.expand(q.shape[0], G, G)
        allowed &= gm[:, gi][:, :, gi]
    if causal:
        allowed &= gi[:, None] >= gi[None, :]
    empty = ~allowed.any(-1)
    out = F.scaled_dot_product_attention(qh, kh, vh,
                                         attn_mask=(allowed | empty[..., None])[:, None])
    return out.masked_fill(empty[:, None, :, None], 0.0).transpose(1, 2)


def _in_dtype(q, k, v, *, num_views, rays, pose, ray_freqs, pose_freqs, group_size, group_mask,
              causal_groups):
    """PyTorch in the tokens' dtype: rotated tokens rounded to it, then masked SDPA."""
    return _independent(q, k, v, (rays, pose, ray_freqs, pose_freqs), num_views, group_size,
                        group_mask, causal_groups)


@pytest.mark.parametrize("B,S,H,H_kv,D,V,group_size,kind,causal", CASES)
def test_reference_is_masked_softmax_attention(B, S, H, H_kv, D, V, group_size, kind, causal):
    q, k, v = (t.detach() for t in _tokens(B, S, H, H_kv, D, F64))
    geo = random_geometry(B, S, V, D, dtype=F64)
    mask = _mask(kind, B, S, group_size)
    got = reference.cross_view_attention(q, k, v, num_views=V, rays=geo[0], pose=geo[1],
                                         ray_freqs=geo[2], pose_freqs=geo[3],
                                         group_size=group_size, group_mask=mask,
                                         causal_groups=causal)
    want = _independent(q, k, v, geo, V, group_size, mask, causal)
    assert_close("out", got, want, atol=1e-12, rtol=1e-10)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16], ids=["fp32", "fp16"])
@pytest.mark.parametrize("B,S,H,H_kv,D,V,group_size,kind,causal", CASES)
@pytest.mark.parametrize("backend", _backends())
def test_backend_matches_reference(backend, B, S, H, H_kv, D, V, group_size, kind, causal,
                                   dtype):
    if backend == "cpp" and dtype == torch.float16:
        pytest.skip("the cpp backend takes float32/float64 tokens")
    if backend == "triton" and DEVICE == "cpu" and S > 100 and dtype == torch.float16:
        pytest.skip("the long interpreted cases run in float32 only")
    _check_backend(backend, B, S, H, H_kv, D, V, group_size, kind, causal, dtype)


def _check_backend(backend, B, S, H, H_kv, D, V, group_size, kind, causal, dtype):
    """Outputs and gradients of q, k, v and the rays by flash-attn's rule (float64 reference,
    PyTorch's masked SDPA in the dtype as the base); zero rows and gradients where no key is
    allowed."""
    q, k, v = _tokens(B, S, H, H_kv, D, dtype)
    rays, pose, rf, pf = random_geometry(B, S, V, D)
    rays.requires_grad_()
    mask = _mask(kind, B, S, group_size)
    dout = torch.randn(B, S, H, D, device=DEVICE, dtype=dtype)

    def run(fn, tokens, rays):
        out = fn(*tokens, num_views=V, rays=rays, pose=pose, ray_freqs=rf, pose_freqs=pf,
                 group_size=group_size, group_mask=mask, causal_groups=causal)
        return (out, *torch.autograd.grad(out, (*tokens, rays), dout.to(out.dtype)))

    got = run(lambda *t, **kw: ops.cross_view_attention(*t, **kw, backend=backend),
              (q, k, v), rays)
    ref = run(reference.cross_view_attention,
              [t.detach().to(F64).requires_grad_() for t in (q, k, v)],
              rays.detach().to(F64).requires_grad_())
    base = run(_in_dtype, [t.detach().requires_grad_() for t in (q, k, v)],
               rays.detach().requires_grad_())
    for i, name in enumerate(("out", "dq", "dk", "dv", "drays")):
        assert got[i].dtype == (rays.dtype if name == "drays" else dtype), (name, got[i].dtype)
        assert_flash_close(name, got[i], ref[i], base[i], factor=2.0 if i == 0 else 3.0,
                           atol=1e-5 if dtype == torch.float32 else 1e-3)
    if kind is not None and "empty" in kind:
        rows = slice(S - group_size, S)
        assert torch.equal(got[0][:, rows], torch.zeros_like(got[0][:, rows])), "empty rows"
        assert torch.equal(got[1][:, rows], torch.zeros_like(got[1][:, rows])), "their dq"


@pytest.mark.parametrize("S,group_size,row_block,col_block,rows_are_keys,batched", [
    pytest.param(100, 10, 32, 16, False, False, id="tails-both-axes"),
    pytest.param(96, 24, 32, 32, True, True, id="keys-on-rows-batched"),
    pytest.param(64, 64, 16, 32, False, False, id="one-group"),
])
def test_block_map_lists_the_blocks_a_program_visits(S, group_size, row_block, col_block,
                                                      rows_are_keys, batched):
    """The triton kernels' block map against the token mask, block pair by block pair: kind 0
    where every pair is allowed (never the loop's tail block), kind 1 where some are, no entry
    where none are; indices ascending."""
    from paiworld.kernels.attention.blocks import block_map

    G = S // group_size
    groups = torch.rand(2 if batched else 1, G, G) < 0.5
    got = block_map(groups.to(torch.int8), group_size, S, row_block, col_block, rows_are_keys)
    for b in range(groups.shape[0]):
        tokens = groups[b].repeat_interleave(group_size, 0).repeat_interleave(group_size, 1)
        if rows_are_keys:
            tokens = tokens.T
        for r, r0 in enumerate(range(0, S, row_block)):
            expect = ([], [])
            for c, c0 in enumerate(range(0, S, col_block)):
                pairs = tokens[r0:r0 + row_block, c0:c0 + col_block]
                if pairs.all() and c0 + col_block <= S:
                    expect[0].append(c)
                elif pairs.any():
                    expect[1].append(c)
            for kind in (0, 1):
                n = int(got[b, r, kind, 0])
                listed = got[b, r, kind, 1:1 + n].tolist()
                assert listed == expect[kind], f"batch {b} row block {r} kind {kind}"


@pytest.mark.slow
def test_forbidden_blocks_are_never_read():
    """NaN in every value of the key blocks a query block may not attend to: the triton kernels
    skip those blocks (a masked visit would multiply p = 0 by NaN), so its output and dq stay
    finite, as the reference's."""
    if "triton" not in ops.available_backends("cross_view_attention", DEVICE):
        pytest.skip(f"triton backend unavailable on {DEVICE}")
    B, S, H, D, L = 1, 384, 2, 16, 64  # groups aligned with the tiles: no partial block
    q, k, v = _tokens(B, S, H, H, D, torch.float32)
    with torch.no_grad():
        v[:, 3 * L:] = float("nan")  # the last three groups; groups 0-2 see groups 0-2 only
    out = ops.cross_view_attention(q, k, v, num_views=1, group_size=L, causal_groups=True,
                                   backend="triton")
    dq, = torch.autograd.grad(out[:, :2 * L].sum(), (q,))
    assert torch.isfinite(out[:, :3 * L]).all(), "queries of groups 0-2 read a forbidden block"
    assert torch.isfinite(dq[:, :3 * L]).all(), "dq read a forbidden block"
    assert out[:, 3 * L:].isnan().all(), "the NaN values reach the queries allowed to see them"


@pytest.mark.gpu
@pytest.mark.parametrize("S,group_size,kind,causal,H_kv", [
    pytest.param(3600, 1200, "shared", False, 2, id="3-views-x-1200-gqa4"),
    pytest.param(3600, 900, None, True, 8, id="4-causal-frames-x-900"),
    pytest.param(3600, 720, "batched-empty", False, 1, id="L720-cuts-tiles-mqa"),
])
def test_gpu_masked_attention_at_training_lengths(S, group_size, kind, causal, H_kv):
    """bf16 at training lengths on the triton backend, outputs and gradients by flash-attn's
    rule against PyTorch's masked SDPA in bf16."""
    _check_backend("triton", 1, S, 8, H_kv, 128, 3, group_size, kind, causal, torch.bfloat16)


def test_empty_rows_give_zero_and_minus_inf_lse():
    """Every key masked for group 0: out 0, lse -inf, finite zero gradients, through lse too."""
    B, S, H, D, L = 1, 8, 2, 16, 4
    q, k, v = _tokens(B, S, H, H, D, torch.float32)
    mask = torch.tensor([[False, False], [True, True]], device=DEVICE)
    out, lse = ops.cross_view_attention(q, k, v, num_views=2, group_size=L, group_mask=mask,
                                        return_lse=True)
    assert torch.equal(out[:, :L], torch.zeros_like(out[:, :L]))
    assert torch.isneginf(lse[..., :L]).all() and torch.isfinite(lse[..., L:]).all()
    loss = out.sum() + lse[..., L:].sum() + torch.where(torch.isfinite(lse), lse, 0.0).sum()
    dq, dk, dv = torch.autograd.grad(loss, (q, k, v))
    assert torch.isfinite(dq).all() and torch.isfinite(dk).all() and torch.isfinite(dv).all()
    assert torch.equal(dq[:, :L], torch.zeros_like(dq[:, :L]))


def test_nan_in_nan_out_with_a_mask():
    """A NaN key reaches the queries that attend to it on every backend. The reference and
    the triton kernels keep it from the queries that mask it; PyTorch's SDPA adds the mask to
    the scores, so on the SDPA routes it reaches those too (more NaN, never less)."""
    B, S, H, D, L = 1, 8, 2, 16, 4
    q, k, v = (t.detach() for t in _tokens(B, S, H, H, D, torch.float32))
    k[0, 5, 0, 3] = float("nan")  # a key of group 1
    mask = torch.tensor([[True, False], [True, True]], device=DEVICE)
    for backend in ("reference", *ops.available_backends("cross_view_attention", DEVICE)):
        out = ops.cross_view_attention(q, k, v, num_views=2, group_size=L, group_mask=mask,
                                       backend=backend)
        assert out[0, L:, 0].isnan().all(), f"{backend}: group 1 attends to the NaN key"
        if backend in ("reference", "triton"):
            assert not out[0, :L].isnan().any(), f"{backend}: group 0 masks the NaN key"


@pytest.mark.slow
@pytest.mark.parametrize("backend", _backends())
def test_compiles_with_a_mask_and_gqa(backend):
    B, S, H, D, V = 1, 12, 4, 16, 3
    q, k, v = (t.detach() for t in _tokens(B, S, H, 2, D, torch.float32))
    geo = random_geometry(B, S, V, D)
    mask = torch.rand(V, V, device=DEVICE) < 0.7

    def f(q, k, v, mask):
        return ops.cross_view_attention(q, k, v, num_views=V, rays=geo[0], pose=geo[1],
                                        group_size=S // V, group_mask=mask, causal_groups=True,
                                        backend=backend)

    compiled = torch.compile(f, backend="aot_eager", fullgraph=True)
    assert_close("compiled", compiled(q, k, v, mask), f(q, k, v, mask), atol=1e-6)


@pytest.mark.parametrize("kwargs,error,match", [
    pytest.param(dict(group_mask=torch.ones(3, 3, dtype=torch.bool)), ValueError,
                 "^group_mask and causal_groups need group_size", id="mask-without-size"),
    pytest.param(dict(causal_groups=True), ValueError, "need group_size", id="causal-without-size"),
    pytest.param(dict(group_size=5), ValueError, "^group_size=5 must divide S=12",
                 id="size-not-dividing"),
    pytest.param(dict(group_size=0), ValueError, "^group_size must be >= 1", id="size-zero"),
    pytest.param(dict(group_size=4, group_mask=torch.ones(3, 3)), TypeError,
                 "^group_mask must have dtype torch.bool", id="mask-not-bool"),
    pytest.param(dict(group_size=4, group_mask=torch.ones(4, 4, dtype=torch.bool)), ValueError,
                 r"^group_mask must have shape \(G, G\) = \(3, 3\)", id="mask-wrong-shape"),
    pytest.param(dict(group_size=4, group_mask=[[True]]), TypeError,
                 "^group_mask must be a torch.Tensor", id="mask-not-tensor"),
    pytest.param(dict(group_size=4, causal_groups=1), TypeError,
                 "^causal_groups must be a bool", id="causal-not-bool"),
])
def test_bad_masks_are_clear_errors(kwargs, error, match):
    q, k, v = (t.detach() for t in _tokens(2, 12, 4, 4, 16, torch.float32))
    with pytest.raises(error, match=match):
        ops.cross_view_attention(q, k, v, num_views=3, **kwargs)


@pytest.mark.parametrize("k_heads,v_heads,match", [
    pytest.param(3, 3, r"^k must have shape \(B, S, H_kv, D\) .* H_kv dividing H=4", id="3-of-4"),
    pytest.param(2, 1, r"^v must have the shape of k", id="k-v-differ"),
])
def test_bad_kv_heads_are_clear_errors(k_heads, v_heads, match):
    q = torch.randn(1, 6, 4, 16, device=DEVICE)
    k, v = torch.randn(1, 6, k_heads, 16, device=DEVICE), torch.randn(1, 6, v_heads, 16,
                                                                     device=DEVICE)
    with pytest.raises(ValueError, match=match):
        ops.cross_view_attention(q, k, v, num_views=2)


# FlexAttention's route of the sdpa backend: its block of 128 tokens against groups that cut
# it, a tail block, batched masks with an empty group, a mask shared by the batch, GQA,
# causal groups.
FLEX_CASES = [
    pytest.param(2, 339, 4, 2, 32, 3, 113, "batched-empty", False, id="S339-L113-gqa2-empty"),
    pytest.param(1, 600, 2, 1, 80, 5, 120, None, True, id="S600-causal-mqa-D80",
                 marks=pytest.mark.slow),
    pytest.param(2, 384, 2, 2, 16, 3, 128, "shared", True, id="S384-block-aligned-shared",
                 marks=pytest.mark.slow),
]


def _flex_route(monkeypatch, force: bool) -> list:
    """Records the sdpa route's FlexAttention calls (the list returned); ``force``: take the
    route on any device, as on CUDA."""
    module = importlib.import_module("paiworld.ops.cross_view_attention")
    calls, real = [], module.flex_group_attention
    monkeypatch.setattr(module, "flex_group_attention", lambda *a: calls.append(1) or real(*a))
    if force:
        monkeypatch.setattr(module, "uses_flex", lambda q: True)
    return calls


@pytest.mark.parametrize("B,S,H,H_kv,D,V,group_size,kind,causal", FLEX_CASES)
def test_sdpa_route_flex_attention_forward(monkeypatch, B, S, H, H_kv, D, V, group_size, kind,
                                           causal):
    """The sdpa backend's FlexAttention route (taken on CUDA; here forced, compiled for the
    CPU, forward only: PyTorch's CPU FlexAttention has no backward) against the float64
    reference; skipped or wrongly listed blocks show in the output."""
    calls = _flex_route(monkeypatch, force=True)
    q, k, v = (t.detach() for t in _tokens(B, S, H, H_kv, D, torch.float32))
    geo = random_geometry(B, S, V, D)
    mask = _mask(kind, B, S, group_size)
    kwargs = dict(num_views=V, rays=geo[0], pose=geo[1], ray_freqs=geo[2], pose_freqs=geo[3],
                  group_size=group_size, group_mask=mask, causal_groups=causal)
    got = ops.cross_view_attention(q, k, v, backend="sdpa", **kwargs)
    assert calls, "the sdpa route did not run FlexAttention"
    want = reference.cross_view_attention(*(t.to(F64) for t in (q, k, v)), **kwargs)
    base = _in_dtype(q, k, v, **kwargs)
    assert_flash_close("out", got, want, base, factor=2.0, atol=1e-5)
    if kind is not None and "empty" in kind:
        rows = slice(S - group_size, S)
        assert torch.equal(got[:, rows], torch.zeros_like(got[:, rows])), "empty rows"


EMPTY = [pytest.param(0, 12, id="no-batch"), pytest.param(2, 0, id="no-tokens")]


def _check_empty(B, S, dtype, masked):
    """Empty tokens on the sdpa backend, under a mask or not: empty outputs and gradients of
    the inputs' shapes."""
    q, k, v = _tokens(B, S, 4, 2, 16, dtype)
    mask = dict(group_size=4 if S else 1, causal_groups=True) if masked else {}
    out = ops.cross_view_attention(q, k, v, num_views=1, backend="sdpa", **mask)
    assert isinstance(out, torch.Tensor) and out.shape == q.shape, out
    grads = torch.autograd.grad(out.sum(), (q, k, v), allow_unused=True)
    assert [None if g is None else g.shape for g in grads] == [q.shape, k.shape, v.shape]


@pytest.mark.parametrize("masked", [True, False], ids=["masked", "unmasked"])
@pytest.mark.parametrize("B,S", EMPTY)
def test_sdpa_route_empty_tokens(B, S, masked):
    _check_empty(B, S, torch.float32, masked)


@pytest.mark.gpu
@pytest.mark.parametrize("masked", [True, False], ids=["masked", "unmasked"])
@pytest.mark.parametrize("B,S", EMPTY)
def test_gpu_sdpa_masks_empty_tokens(B, S, masked):
    """bf16 on CUDA, where non-empty masked tokens would take FlexAttention and SDPA's kernels
    can return no tensor for an empty batch."""
    _check_empty(B, S, torch.bfloat16, masked)


def test_sdpa_route_flex_attention_compiles_per_shape(monkeypatch):
    """Masks of 3, 6 and 8 groups over one length share the FlexAttention route's one compile
    (forced, as on CUDA; CPU forward), each matching the reference; past Dynamo's recompile
    limit the route raises an error naming it rather than run FlexAttention's eager path,
    which materialises every score."""
    from torch._dynamo.utils import counters

    _flex_route(monkeypatch, force=True)
    torch._dynamo.reset()
    counters.clear()
    B, S, H, D = 1, 240, 2, 16
    q, k, v = (t.detach() for t in _tokens(B, S, H, 2, D, torch.float32))
    for G in (3, 6, 8):
        mask = _group_mask(1, G, batched=False, empty_row=False)
        kwargs = dict(num_views=1, group_size=S // G, group_mask=mask)
        got = ops.cross_view_attention(q, k, v, backend="sdpa", **kwargs)
        want = reference.cross_view_attention(*(t.to(F64) for t in (q, k, v)), **kwargs)
        assert_close(f"{G} groups", got, want, atol=1e-5)
    assert counters["stats"]["unique_graphs"] == 1, dict(counters["stats"])
    q, k, v = (t.detach() for t in _tokens(B, 2 * S, H, 2, D, torch.float32))
    with torch._dynamo.config.patch(recompile_limit=1):
        with pytest.raises(RuntimeError, match="recompile_limit"):
            ops.cross_view_attention(q, k, v, backend="sdpa", num_views=1, group_size=S // 3,
                                     group_mask=_group_mask(1, 6, batched=False,
                                                            empty_row=False))


def test_sdpa_route_flex_attention_under_compile(monkeypatch):
    """The FlexAttention route (forced, as on CUDA) under ``torch.compile``: the block mask
    built in a graph of its own, whose inputs include the group table (``aot_eager``:
    FlexAttention's eager path; Inductor's lowering, which takes a ``mask_mod``'s captured
    tensors only as graph inputs, is the GPU test's: its CPU template fails to build in some
    processes); two masks of one shape match the reference."""
    calls = _flex_route(monkeypatch, force=True)
    B, S, H, D, V = 1, 384, 4, 32, 3
    q, k, v = (t.detach() for t in _tokens(B, S, H, 2, D, torch.float32))
    compiled = torch.compile(functools.partial(ops.cross_view_attention, num_views=V,
                                               group_size=S // V, backend="sdpa"),
                             backend="aot_eager")
    for mask in (torch.eye(V, dtype=torch.bool, device=DEVICE),
                 torch.ones(V, V, dtype=torch.bool, device=DEVICE).tril()):
        with torch.no_grad():
            got = compiled(q, k, v, group_mask=mask)
        want = reference.cross_view_attention(*(t.to(F64) for t in (q, k, v)), num_views=V,
                                              group_size=S // V, group_mask=mask)
        assert_close("compiled", got, want, atol=1e-5)
    assert calls, "the sdpa route did not run FlexAttention"


@pytest.mark.gpu
@pytest.mark.parametrize("S,group_size,kind,causal,H_kv", [
    pytest.param(3600, 1200, "shared", False, 2, id="3-views-x-1200-gqa4"),
    pytest.param(3600, 720, "batched-empty", False, 1, id="L720-cuts-tiles-mqa"),
    pytest.param(1200, 400, None, True, 8, id="3-causal-frames-x-400"),
])
def test_gpu_sdpa_masks_through_flex_attention(monkeypatch, S, group_size, kind, causal, H_kv):
    """bf16 at training lengths on the sdpa backend (FlexAttention on CUDA), outputs and
    gradients by flash-attn's rule."""
    calls = _flex_route(monkeypatch, force=False)
    _check_backend("sdpa", 1, S, 8, H_kv, 128, 3, group_size, kind, causal, torch.bfloat16)
    assert calls, "the sdpa route did not run FlexAttention"


@pytest.mark.gpu
def test_gpu_sdpa_masks_compile():
    """The sdpa backend's FlexAttention route under ``torch.compile`` (Inductor), two masks
    of one shape: the outputs match the eager call."""
    B, S, H, D, V = 1, 600, 4, 64, 3
    q, k, v = (t.detach() for t in _tokens(B, S, H, 2, D, torch.bfloat16))
    compiled = torch.compile(functools.partial(ops.cross_view_attention, num_views=V,
                                               group_size=S // V, backend="sdpa"))
    for _ in range(2):
        mask = torch.rand(V, V, device=DEVICE) < 0.6
        want = ops.cross_view_attention(q, k, v, num_views=V, group_size=S // V,
                                        group_mask=mask, backend="sdpa")
        assert_close("compiled", compiled(q, k, v, group_mask=mask), want, atol=2e-2)
