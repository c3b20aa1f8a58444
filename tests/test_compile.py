"""``torch.compile`` readiness of ``paiworld.nn`` and the registered ``paiworld::`` ops (CPU).

- A training step of a tiny ``MultiViewDiT`` (flow matching + Latent 3D-REPA) traces with no
  graph break (so none inside ``paiworld.ops``), on the reference backend and, when built, the
  cpp backend; compiled (``fullgraph=True``, ``COMPILE_BACKEND``), its loss and gradients
  equal the eager step's.
- ``torch.library.opcheck`` on every registered ``paiworld::`` op, with arguments recorded
  from real calls of the public ops (forward and backward), so the checks need no knowledge
  of each backend's op signatures.
"""
from __future__ import annotations

import os
import subprocess
import sys
import warnings

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

import paiworld
from paiworld import ops
from paiworld.ops._backends import BACKENDS as OP_BACKENDS
from paiworld.nn import Latent3DREPA, MultiViewDiT, MultiViewDiTConfig, flow_matching_loss
from tests.test_nn import make_cameras, perturb_zero_inits
from tests.utils import REPO, assert_close

# Everything torch.compile does short of code generation: dynamo capture (fullgraph, so any
# graph break fails), fake-tensor propagation through the ops' fake kernels, AOTAutograd's
# functionalised joint forward/backward graph, run op by op. Inductor's CPU codegen of the
# same graph takes minutes on the 2-core CI machine and tests torch, not these ops.
COMPILE_BACKEND = "aot_eager"
OPS_DIR = os.path.dirname(ops.__file__)
PAIWORLD_DIR = os.path.dirname(paiworld.__file__)


def _backend_param(backend: str):
    reason = None
    if backend == "cpp":
        from paiworld import _cpp

        reason = _cpp.unavailable_reason()
    return pytest.param(backend, marks=pytest.mark.skipif(
        reason is not None, reason=f"cpp backend unavailable: {reason}"))


BACKENDS = [_backend_param("reference"), _backend_param("cpp")]
# Fixed Geo-RoPE ladders run the rotation inside the attention op; learned scales run
# GeoRoPE's autograd.Function (op forward, op backward with negated frequencies) first.
ROPE_SCALES = [pytest.param(False, id="fixed_rope"), pytest.param(True, id="learned_rope")]


def tiny_step(backend: str, learnable_rope_scale: bool):
    """``(step, inputs, modules)``: a tiny DiT + REPA training loss and its inputs.

    Two blocks: block 0 temporal attention + cross-view attention, block 1 spatial-concat; REPA
    on block 0. Noise and flow times are inputs; the REPA anchors come from the global RNG (a
    ``torch.Generator`` argument is not traceable by dynamo).
    """
    config = MultiViewDiTConfig(latent_channels=2, patch_size=2, dim=16, depth=2, num_heads=2,
                                cross_view_layers=(0,), spatial_concat_period=2, text_dim=4,
                                action_channels=0, repa_layer=0, mlp_ratio=2.0,
                                attention_backend=backend, time_embed_dim=16,
                                learnable_rope_scale=learnable_rope_scale)
    model = MultiViewDiT(config)
    repa = Latent3DREPA(config.dim, 3, spatial_anchors=3, temporal_anchors=5, backend=backend)
    perturb_zero_inits(model)
    B, V, T, hw = 1, 2, 2, (4, 4)
    cams = make_cameras(B, T, V, (2, 2))
    z0 = torch.randn(B, V, config.latent_channels, T, *hw)
    inputs = dict(z0=z0, s=torch.rand(B), noise=torch.randn_like(z0),
                  text=torch.randn(B, config.text_dim), teacher=torch.randn(B, V, 3, 3, 3, 3))

    def step(z0, s, noise, text, teacher):
        loss, feats = flow_matching_loss(model, z0, s=s, noise=noise, return_features=True,
                                         text=text, cameras=cams)
        loss_repa, _ = repa(feats, teacher, num_frames=T, grid_hw=cams.grid_hw)
        return loss + loss_repa

    return step, inputs, (model, repa)


def _grads(modules):
    return {f"{i}.{n}": p.grad.clone() for i, m in enumerate(modules)
            for n, p in m.named_parameters()}


def _frames_in_paiworld_ops(reason) -> list[str]:
    return [f"{f.filename}:{f.lineno} ({f.name})" for f in reason.user_stack
            if f.filename.startswith(OPS_DIR) or f.filename.startswith(PAIWORLD_DIR + os.sep
                                                                        + "reference")]


@pytest.mark.slow
@pytest.mark.parametrize("learnable_rope_scale", ROPE_SCALES)
@pytest.mark.parametrize("backend", BACKENDS)
def test_training_step_has_no_graph_break(backend, learnable_rope_scale):
    step, inputs, _ = tiny_step(backend, learnable_rope_scale)
    torch._dynamo.reset()
    explanation = torch._dynamo.explain(step)(**inputs)
    inside_ops = [(str(r.reason).splitlines()[0], _frames_in_paiworld_ops(r))
                  for r in explanation.break_reasons if _frames_in_paiworld_ops(r)]
    assert not inside_ops, f"graph breaks inside paiworld.ops: {inside_ops}"
    assert explanation.graph_break_count == 0, (
        f"{explanation.graph_break_count} graph breaks: "
        f"{[str(r.reason).splitlines()[0] for r in explanation.break_reasons]}")


@pytest.mark.slow
@pytest.mark.parametrize("learnable_rope_scale", ROPE_SCALES)
@pytest.mark.parametrize("backend", BACKENDS)
def test_compiled_training_step_matches_eager(backend, learnable_rope_scale):
    step, inputs, modules = tiny_step(backend, learnable_rope_scale)
    torch._dynamo.reset()
    compiled = torch.compile(step, fullgraph=True, backend=COMPILE_BACKEND)
    torch.manual_seed(1234)
    loss_c = compiled(**inputs)
    loss_c.backward()
    grads_c = _grads(modules)
    for m in modules:
        m.zero_grad(set_to_none=True)
    torch.manual_seed(1234)
    loss_e = step(**inputs)
    loss_e.backward()
    grads_e = _grads(modules)
    assert_close("loss", loss_c, loss_e, atol=1e-6, rtol=1e-6)
    assert grads_c.keys() == grads_e.keys()
    for name in grads_e:
        assert_close(f"grad {name}", grads_c[name], grads_e[name], atol=1e-6, rtol=1e-5)


# ----------------------------------------------------------------------------- opcheck

class _RecordPaiworldOps(TorchDispatchMode):
    """Records the first call of every ``paiworld::`` op overload, arguments cloned.

    In the forward phase inputs keep ``requires_grad`` (opcheck then checks the op's autograd
    registration); in the backward phase they get none, as backward ops need no formula.
    """

    def __init__(self):
        super().__init__()
        self.calls = {}
        self.differentiable = True

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func.namespace == "paiworld" and func not in self.calls:
            keep = self.differentiable
            self.calls[func] = torch.utils._pytree.tree_map_only(
                torch.Tensor, lambda t: t.detach().clone().requires_grad_(keep and t.requires_grad),
                (args, kwargs))
        return func(*args, **kwargs)

    def run(self, loss_fn, create_graph: bool) -> None:
        """Record the forward of ``loss_fn()`` and then its backward, recording a graph if
        ``create_graph`` (as ``torch.compile`` does: without one the rotary kernels' backward
        calls their launchers, not their custom ops)."""
        self.differentiable = True
        with self:
            loss = loss_fn()
        self.differentiable = False
        with self, warnings.catch_warnings():
            # The leaves' .grad referencing their own graph: these leaves die with the call.
            warnings.filterwarnings("ignore", "Using backward\\(\\) with create_graph")
            torch.autograd.backward(loss, create_graph=create_graph)


def _public_op_calls(backend: str) -> list[tuple[str, list]]:
    """``(op, [loss_fn, ..])``: calls of every public op on ``backend`` reduced to a scalar
    (tiny shapes, both pair layouts, with and without geometry, with lse, partial rotary)."""
    B, V, L, H, D = 2, 2, 3, 2, 16
    S = V * L
    rays, pose, rf, pf = _geometry(B, S, V, D)

    def leaf(*shape):
        return torch.randn(*shape, requires_grad=True)

    def geo_rope(interleaved):
        return ops.geo_rope(leaf(B, S, H, D), rays, pose, rf, pf, num_views=V,
                            interleaved=interleaved, backend=backend).sum()

    def geo_rope_qk(interleaved):
        qr, kr = ops.geo_rope_qk(leaf(B, S, H, D), leaf(B, S, H, D), rays, pose, rf, pf,
                                 num_views=V, interleaved=interleaved, backend=backend)
        return qr.sum() + kr.square().sum()

    def attention(geometry, interleaved=True, return_lse=False):
        q, k, v = leaf(B, S, H, D), leaf(B, S, H, D), leaf(B, S, H, D)
        kw = dict(rays=rays, pose=pose, ray_freqs=rf, pose_freqs=pf) if geometry else {}
        out = ops.cross_view_attention(q, k, v, num_views=V, interleaved=interleaved,
                                       return_lse=return_lse, backend=backend, **kw)
        return out[0].square().sum() + out[1].sum() if return_lse else out.square().sum()

    angles = torch.randn(1, S, D // 4)

    def rope(interleaved):
        return ops.rope(leaf(B, S, H, D), angles, interleaved=interleaved, rotary_dim=D // 2,
                        backend=backend).square().sum()

    def rope_qk(interleaved):
        qr, kr = ops.rope_qk(leaf(B, S, H, D), leaf(B, S, H, D), angles,
                             interleaved=interleaved, rotary_dim=D // 2, backend=backend)
        return qr.sum() + kr.square().sum()

    def relation_loss():
        return ops.relation_loss(leaf(3, 7, 5), torch.randn(3, 7, 4),
                                 torch.randint(0, 7, (3, 4)), backend=backend)

    def relation_loss_ops():
        # The triton relation loss reaches its custom ops only under torch.compile (eagerly it
        # skips their dispatch): call them directly so that opcheck sees them.
        return torch.ops.paiworld.relation_loss_fwd(leaf(3, 7, 5), torch.randn(3, 7, 4),
                                                    torch.randint(0, 7, (3, 4)), 1.0, True)[0]

    def qk_norm_rope(geometry, interleaved):
        rotation = (dict(rays=rays, pose=pose, ray_freqs=rf, pose_freqs=pf, num_views=V)
                    if geometry else dict(angles=torch.randn(1, S, D // 2)))
        qr, kr = ops.qk_norm_rope(leaf(B, S, H, D), leaf(B, S, 1, D), leaf(D), leaf(D),
                                  interleaved=interleaved, backend=backend, **rotation)
        return qr.sum() + kr.square().sum()

    attention_calls = [lambda: attention(True), lambda: attention(True, interleaved=False),
                       lambda: attention(False)]
    if backend != "cpp":
        attention_calls.append(lambda: attention(True, return_lse=True))
    return [("geo_rope", [lambda: geo_rope(True), lambda: geo_rope(False)]),
            ("geo_rope_qk", [lambda: geo_rope_qk(True), lambda: geo_rope_qk(False)]),
            ("rope", [lambda: rope(True), lambda: rope(False)]),
            ("rope_qk", [lambda: rope_qk(True), lambda: rope_qk(False)]),
            ("cross_view_attention", attention_calls),
            ("relation_loss", [relation_loss] + ([relation_loss_ops] if backend == "triton"
                                                  else [])),
            *([("qk_norm_rope", [lambda: qk_norm_rope(True, True),
                                 lambda: qk_norm_rope(False, False)])]
              if backend in OP_BACKENDS["qk_norm_rope"] else [])]


def _geometry(B, S, V, D):
    from tests.utils import random_geometry

    return random_geometry(B, S, V, D, device="cpu")


def _cpu_op_backends() -> list[str]:
    """Backends other than the reference that can run on CPU here."""
    return [b for b in ("triton", "cpp") if b in ops.available_backends("geo_rope", "cpu")]


def _registered_paiworld_ops() -> set[str]:
    return {name for name in torch._C._dispatch_get_all_op_names()
            if name.startswith("paiworld::")}


def _op_name(op: torch._ops.OpOverload) -> str:
    base = f"paiworld::{op._opname}"
    return base if op._overloadname == "default" else f"{base}.{op._overloadname}"


@pytest.mark.slow
def test_opcheck_every_registered_op():
    recorder = _RecordPaiworldOps()
    ran, unavailable = [], []
    for backend in _cpu_op_backends():
        for op, loss_fns in _public_op_calls(backend):
            try:
                for loss_fn in loss_fns:  # the relation loss has no double backward
                    recorder.run(loss_fn, create_graph=op != "relation_loss")
                ran.append(f"{op}/{backend}")
            except ops.BackendUnavailableError:
                unavailable.append(f"{op}/{backend}")
    registered = _registered_paiworld_ops()
    if not registered:
        pytest.skip(f"no paiworld:: op is registered in this build (CPU backends tried: "
                    f"{_cpu_op_backends() or 'none'}; unavailable: {unavailable})")
    unchecked = registered - {_op_name(op) for op in recorder.calls}
    assert not unchecked, (f"registered ops {sorted(unchecked)} were not reached by the public "
                           f"ops ({ran}), so opcheck cannot test them")
    for op, (args, kwargs) in recorder.calls.items():
        torch.library.opcheck(op, args, kwargs,
                              test_utils=_OPCHECK_LIMITS.get(_op_name(op), _ALL_OPCHECKS))


_ALL_OPCHECKS = ("test_schema", "test_autograd_registration", "test_faketensor",
                 "test_aot_dispatch_dynamic")
# The triton relation loss's forward hands its backward a state (h in the future gradient's
# buffer) that the backward overwrites with the gradient: AOT's check, which returns every
# output of the op to the caller, rejects that. Its compiled forward + backward is checked in
# tests/test_relation_loss_triton.py::test_compiles_as_one_opaque_op (aot_eager, inductor).
_OPCHECK_LIMITS = {"paiworld::relation_loss_fwd": _ALL_OPCHECKS[:3]}


_FIRST_USE = """
import torch
from paiworld import ops
from tests.utils import random_geometry
x = torch.randn(1, 6, 2, 8)
g = random_geometry(1, 6, 2, 8, device="cpu")
for backend in ("cpp", "auto"):
    step = torch.compile(lambda x: ops.geo_rope(x, *g, num_views=2, backend=backend),
                         backend="aot_eager", fullgraph=True)
    torch.testing.assert_close(step(x), ops.geo_rope(x, *g, num_views=2, backend="reference"))
print("ok")
"""


@pytest.mark.slow
def test_first_cpp_call_may_be_compiled():
    """The process's first use of the cpp backend inside ``torch.compile(fullgraph=True)``
    (the availability check builds or loads the extension while tracing)."""
    if ops.available_backends("geo_rope", "cpu").count("cpp") == 0:
        pytest.skip("cpp backend unavailable")
    env = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    run = subprocess.run([sys.executable, "-c", _FIRST_USE], cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0 and "ok" in run.stdout, run.stderr[-3000:]


@pytest.mark.slow
def test_dynamic_shapes_and_scalars_trace():
    """``dynamic=True``: scalars (``beta``, ``softmax_scale``) and head dims arrive symbolic;
    validation and the default frequency ladders trace, and a second shape reuses the graph's
    code with the right results."""
    def loss(f, t, a, beta):
        return ops.relation_loss(f, t, a, beta=beta, backend="reference")

    def attend(q, rays, pose, scale):
        return ops.cross_view_attention(q, q, q, num_views=2, rays=rays, pose=pose,
                                        softmax_scale=scale, backend="reference")

    compiled_loss = torch.compile(loss, backend=COMPILE_BACKEND, dynamic=True, fullgraph=True)
    compiled_attend = torch.compile(attend, backend=COMPILE_BACKEND, dynamic=True,
                                    fullgraph=True)
    for M, beta in ((7, 0.5), (9, 0.7)):
        f, t, a = torch.randn(2, M, 8), torch.randn(2, M, 4), torch.randint(0, M, (2, 3))
        assert_close(f"loss M={M}", compiled_loss(f, t, a, beta), loss(f, t, a, beta),
                     atol=1e-6)
    for S, scale in ((6, 0.3), (8, 0.4)):
        q = torch.randn(1, S, 2, 8)
        rays = torch.nn.functional.normalize(torch.randn(1, S, 3), dim=-1)
        pose = torch.randn(1, 2, 12)
        assert_close(f"attention S={S}", compiled_attend(q, rays, pose, scale),
                     attend(q, rays, pose, scale), atol=1e-6)
