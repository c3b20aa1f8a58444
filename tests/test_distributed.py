"""paiworld.distributed on CPU: 2 gloo ranks (torch.multiprocessing, spawn).

The two ranks start once for the module (``workers``; they initialise their process group
with ``init_distributed`` from a torchrun-like environment, a free port on 127.0.0.1) and run
one check per test. Every distributed check builds the whole clip identically on every rank
(a fixed seed), runs the single-process computation on it, then the sharded one on the rank's
frames, and compares the rank's part of outputs and gradients (parameter gradients after
summing over the ranks). An exception in a rank fails the test with that rank's traceback.
"""
import copy
import os
import queue
import socket
import time
import traceback

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
import torch.nn.functional as F

from paiworld import ops
from paiworld import distributed as pdist
from paiworld.nn import Cameras, Latent3DREPA, MultiViewDiT, MultiViewDiTConfig
from tests.utils import assert_close

WORLD = 2
STARTUP_S = 300      # the first check also waits for the ranks to import and connect
CHECK_S = 120
GRACE_S = 10


def _serve(rank, port, tasks, results):
    """A rank: join the group from torchrun's variables, then run checks until ``None``."""
    torch.set_num_threads(1)
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(WORLD), LOCAL_RANK=str(rank),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    try:
        pdist.init_distributed("cpu")
    except Exception:
        results.put((rank, traceback.format_exc()))
        return
    while (task := tasks.get()) is not None:
        check, kwargs = task
        try:
            check(**kwargs)
            results.put((rank, None))
        except BaseException:
            results.put((rank, traceback.format_exc()))
    pdist.shutdown_distributed()


class _Workers:
    """The two ranks; restarted after a failed check (the ranks may be out of step)."""

    def __init__(self):
        self.procs = []

    def _start(self):
        ctx = mp.get_context("spawn")
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        self.tasks = [ctx.Queue() for _ in range(WORLD)]
        self.results = ctx.Queue()
        self.procs = [ctx.Process(target=_serve, args=(r, port, self.tasks[r], self.results),
                                  daemon=True) for r in range(WORLD)]
        for p in self.procs:
            p.start()
        self.timeout = STARTUP_S

    def run(self, check, **kwargs):
        if not self.procs:
            self._start()
        for q in self.tasks:
            q.put((check, kwargs))
        deadline = time.monotonic() + self.timeout
        reports = {}
        while len(reports) < WORLD:
            try:
                rank, error = self.results.get(timeout=max(deadline - time.monotonic(), 0.1))
            except queue.Empty:
                break
            reports[rank] = error
            if error:       # the other rank may wait in a collective for the failed one
                deadline = min(deadline, time.monotonic() + GRACE_S)
        self.timeout = CHECK_S
        if len(reports) == WORLD and not any(reports.values()):
            return
        self.close()
        lines = [f"rank {r}:\n{e}" for r, e in sorted(reports.items()) if e]
        lines += [f"rank {r}: no report within the time limit" for r in range(WORLD)
                  if r not in reports]
        raise AssertionError(f"{check.__name__}({kwargs}) failed\n" + "\n".join(lines))

    def close(self):
        for q, p in zip(self.tasks, self.procs):
            if p.is_alive():
                q.put(None)
        for p in self.procs:
            p.join(timeout=10)
            if p.is_alive():
                p.kill()
        self.procs = []


@pytest.fixture(scope="module")
def workers():
    pool = _Workers()
    yield pool
    pool.close()


def _attend(q, k, v):
    return ops.cross_view_attention(q, k, v, num_views=1, backend="reference")


def _tol(dtype):
    return 1e-12 if dtype == torch.float64 else 2e-6


# --------------------------------------------------------------------------- Ulysses attention

def _check_ulysses(dtype, N, T, L, H, D):
    torch.manual_seed(0)
    S = T * L
    q = torch.randn(N, H, S, D, dtype=dtype).transpose(1, 2)          # non-contiguous
    k, v = torch.randn(2, N, S, H, D, dtype=dtype).unbind(0)
    w = torch.randn(N, S, H, D, dtype=dtype)
    full = [t.detach().requires_grad_() for t in (q, k, v)]
    ref = _attend(*full)
    (ref * w).sum().backward()
    local = [pdist.shard_frames(t.detach(), 1, num_frames=T).requires_grad_() for t in (q, k, v)]
    out = pdist.ulysses_attention(*local, _attend)
    (out * pdist.shard_frames(w, 1, num_frames=T)).sum().backward()
    rank = dist.get_rank()
    assert_close(f"rank {rank} out", out, pdist.shard_frames(ref, 1, num_frames=T),
                 atol=_tol(dtype))
    for name, t, r in zip("qkv", local, full):
        assert_close(f"rank {rank} d{name}", t.grad, pdist.shard_frames(r.grad, 1, num_frames=T),
                     atol=_tol(dtype))
    with pytest.raises(ValueError, match="num_heads % world_size"):
        pdist.ulysses_attention(*(t[:, :, :1] for t in local), _attend)


@pytest.mark.parametrize("dtype, N, T, L, H, D", [
    (torch.float64, 2, 4, 3, 4, 8),
    (torch.float32, 1, 2, 5, 2, 16),
])
def test_ulysses_attention_matches_unsharded(workers, dtype, N, T, L, H, D):
    workers.run(_check_ulysses, dtype=dtype, N=N, T=T, L=L, H=H, D=D)


# --------------------------------------------------------------------------- halo exchange

def _check_halo(T, halo):
    torch.manual_seed(0)
    B, Fd = 2, 3
    x = torch.randn(B, T, Fd, dtype=torch.float64)
    ws = torch.randn(WORLD, B, T // WORLD + 2 * halo, Fd, dtype=torch.float64)
    rank = dist.get_rank()
    start, stop = pdist.frame_range(T)
    local = x[:, start:stop].clone().requires_grad_()
    out = pdist.halo_exchange(local, halo, dim=1)
    padded = F.pad(x, (0, 0, halo, halo))
    assert_close(f"rank {rank} halo", out, padded[:, start:stop + 2 * halo], atol=0)
    (out * ws[rank]).sum().backward()
    grad = torch.zeros_like(padded)                       # d(sum over ranks)/d(padded clip)
    for r in range(WORLD):
        grad[:, r * (stop - start):(r + 1) * (stop - start) + 2 * halo] += ws[r]
    assert_close(f"rank {rank} halo grad", local.grad, grad[:, halo + start:halo + stop],
                 atol=1e-14)
    with pytest.raises(ValueError, match="exceeds"):
        pdist.halo_exchange(local, stop - start + 1, dim=1)


@pytest.mark.parametrize("T, halo", [(4, 1), (2, 1), (6, 3)])
def test_halo_exchange_matches_padded_clip(workers, T, halo):
    workers.run(_check_halo, T=T, halo=halo)


# --------------------------------------------------------------------------- REPA loss

def _check_repa_loss(dtype, B, T, N, C1, C2, spatial, temporal, beta):
    torch.manual_seed(0)
    f = torch.randn(B, T * N, C1, dtype=dtype)
    ft = torch.randn(B, T * N, C2, dtype=dtype)
    f[:, 1] = f[:, 0]                                     # a repeated token
    full = f.clone().requires_grad_()
    g_single = torch.Generator().manual_seed(1234)
    loss, parts = ops.latent_3d_repa_loss(full, ft, num_frames=T, spatial_anchors=spatial,
                                          temporal_anchors=temporal, beta=beta,
                                          generator=g_single, backend="reference")
    loss.backward()
    local = pdist.shard_frames(f, 1, num_frames=T).clone().requires_grad_()
    g = torch.Generator().manual_seed(1234)
    d_loss, d_parts = pdist.frame_parallel_repa_loss(
        local, pdist.shard_frames(ft, 1, num_frames=T), num_frames=T, spatial_anchors=spatial,
        temporal_anchors=temporal, beta=beta, generator=g, backend="reference")
    (2.0 * d_loss).backward()
    rank = dist.get_rank()
    tol = _tol(dtype)
    assert_close(f"rank {rank} loss", d_loss, loss.detach(), atol=tol, rtol=tol)
    for name in ("spatial", "temporal"):
        assert_close(f"rank {rank} {name}", d_parts[name], parts[name].detach(), atol=tol,
                     rtol=tol)
    assert_close(f"rank {rank} grad", local.grad,
                 2.0 * pdist.shard_frames(full.grad, 1, num_frames=T), atol=tol)
    assert torch.equal(g.get_state(), g_single.get_state()), \
        f"rank {rank}: the generator advanced differently from the single-process op"


@pytest.mark.parametrize("dtype, B, T, N, C1, C2, spatial, temporal, beta", [
    (torch.float64, 2, 4, 6, 5, 3, 4, 10, 1.0),
    (torch.float32, 1, 2, 9, 8, 8, 16, 7, 0.05),      # spatial anchors clamped to N
    (torch.float64, 2, 2, 4, 3, 5, 2, 1, 0.5),        # one temporal anchor: a rank owns none
])
def test_repa_loss_matches_single_process(workers, dtype, B, T, N, C1, C2, spatial,
                                          temporal, beta):
    workers.run(_check_repa_loss, dtype=dtype, B=B, T=T, N=N, C1=C1, C2=C2,
           spatial=spatial, temporal=temporal, beta=beta)


# --------------------------------------------------------------------------- REPA module

def _check_repa_module(B, V, T, T_teacher, grid_hw):
    torch.manual_seed(0)
    h, w = grid_hw
    N = V * h * w
    repa = Latent3DREPA(8, 6, spatial_anchors=5, temporal_anchors=12, backend="reference")
    feats = torch.randn(B, T * N, 8)
    teacher = torch.randn(B, V, T_teacher, h, w, 6)
    full = feats.clone().requires_grad_()
    loss, parts = repa(full, teacher, num_frames=T, grid_hw=grid_hw,
                       generator=torch.Generator().manual_seed(7))
    loss.backward()
    ref_grads = {n: p.grad.clone() for n, p in repa.named_parameters()}
    repa.zero_grad()
    local = pdist.shard_frames(feats, 1, num_frames=T).clone().requires_grad_()
    d_loss, d_parts = pdist.frame_parallel_repa(repa, local, teacher, num_frames=T,
                                                grid_hw=grid_hw,
                                                generator=torch.Generator().manual_seed(7))
    d_loss.backward()
    pdist.sum_gradients(repa)
    rank = dist.get_rank()
    assert_close(f"rank {rank} loss", d_loss, loss.detach(), atol=1e-6, rtol=1e-5)
    for name in ("spatial", "temporal"):
        assert_close(f"rank {rank} {name}", d_parts[name], parts[name], atol=1e-6, rtol=1e-5)
    assert_close(f"rank {rank} feature grad", local.grad,
                 pdist.shard_frames(full.grad, 1, num_frames=T), atol=1e-7, rtol=1e-4)
    for n, p in repa.named_parameters():
        assert_close(f"rank {rank} {n}.grad", p.grad, ref_grads[n], atol=1e-7, rtol=1e-4)


@pytest.mark.parametrize("B, V, T, T_teacher, grid_hw", [
    (2, 2, 4, 6, (2, 3)),
    (1, 1, 2, 2, (3, 2)),        # one frame per rank: the halo is the whole shard
])
def test_frame_parallel_repa_module_matches_single_process(workers, B, V, T, T_teacher,
                                                           grid_hw):
    workers.run(_check_repa_module, B=B, V=V, T=T, T_teacher=T_teacher, grid_hw=grid_hw)


# --------------------------------------------------------------------------- the DiT

def _random_cameras(B, T, V, grid_hw):
    q, r = torch.linalg.qr(torch.randn(B, T, V, 3, 3))
    R = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1)).unsqueeze(-2)
    R = R * torch.det(R).sign()[..., None, None]
    h, w = grid_hw
    K = torch.zeros(B, T, V, 3, 3)
    K[..., 0, 0], K[..., 1, 1] = 2.0 * w, 2.0 * w
    K[..., 0, 2], K[..., 1, 2], K[..., 2, 2] = w / 2, h / 2, 1.0
    return Cameras(K, R, torch.randn(B, T, V, 3), grid_hw)


def _tiny_dit_config(num_heads=4):
    return MultiViewDiTConfig(latent_channels=3, patch_size=1, dim=8 * num_heads, depth=3,
                              num_heads=num_heads, cross_view_layers=(0, 2),
                              spatial_concat_period=2, text_dim=8, action_channels=2,
                              repa_layer=1, mlp_ratio=2.0, attention_backend="reference",
                              time_embed_dim=16)


def _randomised(module, std=0.3):
    """Random weights everywhere (the zero-initialised AdaLN gates would hide most paths)."""
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn_like(p) * std)
    return module


def _clip(B=2, V=2, T=4, grid_hw=(2, 3)):
    h, w = grid_hw
    return dict(z0=torch.randn(B, V, 3, T, h, w), noise=torch.randn(B, V, 3, T, h, w),
                s=torch.rand(B), text=torch.randn(B, 8), cameras=_random_cameras(B, T, V, grid_hw),
                action_maps=torch.randn(B, V, 2, T, h, w), teacher=torch.randn(B, V, T, h, w, 6))


def _train_loss(model, repa, clip, *, sharded, group=None):
    """Flow matching + 0.5 REPA on ``clip``: on the whole clip, or (``sharded``) on this
    rank's frames of it, the losses then being the clip's, replicated."""
    T = clip["z0"].shape[3]
    grid_hw = clip["cameras"].grid_hw
    z0, noise, action_maps = clip["z0"], clip["noise"], clip["action_maps"]
    cameras = clip["cameras"]
    if sharded:
        z0, noise, action_maps = (pdist.shard_frames(x, 3, group) for x in (z0, noise, action_maps))
        cameras = cameras.select_frames(*pdist.frame_range(T, group))
    s = clip["s"].reshape(-1, 1, 1, 1, 1, 1)
    velocity, features = model((1 - s) * z0 + s * noise, clip["s"], clip["text"], cameras,
                               action_maps=action_maps, return_features=True)
    flow = F.mse_loss(velocity.float(), (noise - z0).float())
    gen = torch.Generator().manual_seed(11)
    if sharded:
        flow = pdist.all_reduce_mean(flow, group)
        l_repa, _ = pdist.frame_parallel_repa(repa, features, clip["teacher"], num_frames=T,
                                              grid_hw=grid_hw, generator=gen, group=group)
    else:
        l_repa, _ = repa(features, clip["teacher"], num_frames=T, grid_hw=grid_hw, generator=gen)
    return flow + l_repa, velocity, features


def _check_dit():
    torch.manual_seed(0)
    model = _randomised(MultiViewDiT(_tiny_dit_config()))
    repa = _randomised(Latent3DREPA(32, 6, spatial_anchors=4, temporal_anchors=9,
                                    backend="reference"))
    clip = _clip()
    T = clip["z0"].shape[3]
    loss, velocity, features = _train_loss(model, repa, clip, sharded=False)
    loss.backward()
    ref = {n: p.grad.clone() for n, p in [*model.named_parameters(), *repa.named_parameters()]}
    model.zero_grad()
    repa.zero_grad()
    pdist.make_frame_parallel(model)
    d_loss, d_velocity, d_features = _train_loss(model, repa, clip, sharded=True)
    d_loss.backward()
    pdist.sum_gradients(model)
    pdist.sum_gradients(repa)
    rank = dist.get_rank()
    assert_close(f"rank {rank} loss", d_loss, loss.detach(), atol=1e-6, rtol=1e-5)
    assert_close(f"rank {rank} velocity", d_velocity, pdist.shard_frames(velocity.detach(), 3),
                 atol=1e-5, rtol=1e-5)
    assert_close(f"rank {rank} features", d_features,
                 pdist.shard_frames(features.detach(), 1, num_frames=T), atol=1e-5, rtol=1e-5)
    for n, p in [*model.named_parameters(), *repa.named_parameters()]:
        scale = ref[n].abs().max().item()
        assert_close(f"rank {rank} {n}.grad", p.grad, ref[n], atol=1e-5 * scale + 1e-7,
                     rtol=1e-4)
    ema = copy.deepcopy(model)                            # e.g. an EMA copy
    assert ema.blocks[0].attn.attend.attend.__self__ is ema.blocks[0].attn
    with torch.no_grad():
        ema_loss, _, _ = _train_loss(ema, repa, clip, sharded=True)
    assert_close(f"rank {rank} copy's loss", ema_loss, d_loss.detach(), atol=0)
    with pytest.raises(ValueError, match="already frame-parallel"):
        pdist.make_frame_parallel(model)
    with pytest.raises(ValueError, match="frame_offset"):
        local = pdist.shard_frames(clip["z0"], 3)
        model(local, clip["s"], clip["text"], clip["cameras"].select_frames(*pdist.frame_range(T)),
              action_maps=pdist.shard_frames(clip["action_maps"], 3), frame_offset=1 - rank)
    with pytest.raises(ValueError, match="num_heads % world_size"):
        pdist.make_frame_parallel(MultiViewDiT(_tiny_dit_config(num_heads=3)))


def test_frame_parallel_dit_matches_unsharded(workers):
    workers.run(_check_dit)


# --------------------------------------------------------------------------- FSDP2

def _check_fsdp_frame_parallel():
    """FSDP2 (fp32) over the frame group, gradients summed: the unsharded step exactly."""
    torch.manual_seed(0)
    model = _randomised(MultiViewDiT(_tiny_dit_config()))
    repa = _randomised(Latent3DREPA(32, 6, spatial_anchors=4, temporal_anchors=9,
                                    backend="reference"))
    clip = _clip()
    loss, _, _ = _train_loss(model, repa, clip, sharded=False)
    loss.backward()
    ref = {n: p.grad.clone() for n, p in [*model.named_parameters(), *repa.named_parameters()]}
    model.zero_grad()
    repa.zero_grad()
    state = {k: v.clone() for k, v in model.state_dict().items()}
    group = dist.group.WORLD
    pdist.make_frame_parallel(model, group)
    pdist.shard_model(model, group, mixed_precision=False, gradient_divide_factor=1.0)
    pdist.shard_model(repa, group, mixed_precision=False, gradient_divide_factor=1.0)
    full = pdist.full_model_state_dict(model)
    d_loss, _, _ = _train_loss(model, repa, clip, sharded=True, group=group)
    d_loss.backward()
    rank = dist.get_rank()
    if rank == 0:
        assert full.keys() == state.keys(), set(full.keys()) ^ set(state.keys())
        for k, v in state.items():
            assert_close(f"state dict {k}", full[k], v, atol=0)
    else:
        assert full == {}, f"rank {rank} got a state dict"
    with pytest.raises(TypeError, match="FSDP-sharded"):
        pdist.sum_gradients(model)
    assert_close(f"rank {rank} loss", d_loss, loss.detach(), atol=1e-6, rtol=1e-5)
    for n, p in [*model.named_parameters(), *repa.named_parameters()]:
        grad = p.grad.full_tensor()
        scale = ref[n].abs().max().item()
        assert_close(f"rank {rank} {n}.grad", grad, ref[n], atol=1e-5 * scale + 1e-7, rtol=1e-4)


def _check_fsdp_mixed_precision(std):
    """FSDP2 data parallel, bf16 compute / fp32 reduce: a step runs and learns; the bf16
    loss is near the fp32 one (weights of ``std`` small enough for bf16 to be accurate)."""
    torch.manual_seed(0)
    model = _randomised(MultiViewDiT(_tiny_dit_config()), std)
    repa = _randomised(Latent3DREPA(32, 6, spatial_anchors=4, temporal_anchors=9,
                                    backend="reference"), std)
    rank = dist.get_rank()
    torch.manual_seed(100 + rank)                         # data parallel: a clip per rank
    clip = _clip()
    with torch.no_grad():
        fp32_loss, _, _ = _train_loss(model, repa, clip, sharded=False)
    mesh = torch.distributed.device_mesh.init_device_mesh("cpu", (WORLD,))
    pdist.shard_model(model, mesh)
    pdist.shard_model(repa, mesh)
    time_dtypes = []  # the flow time as the DiT's forward receives it, after FSDP's hooks
    model.register_forward_pre_hook(lambda m, args: time_dtypes.append(args[1].dtype))
    dtypes = []
    model.blocks[0].mlp.fc1.register_forward_hook(
        lambda m, args, out: dtypes.append((m.weight.dtype, out.dtype)))
    both = torch.nn.ModuleDict({"dit": model, "repa": repa})
    params = list(both.parameters())
    before = [p.full_tensor().clone() for p in params]
    opt = torch.optim.AdamW(params, lr=1e-2)
    loss, _, _ = _train_loss(model, repa, clip, sharded=False)
    loss.backward()
    grad_dtypes = {(p.dtype, p.grad.dtype) for p in params}
    opt.step()
    moved = [not torch.equal(p.full_tensor(), b) for p, b in zip(params, before)]
    opt_state = pdist.full_optimizer_state_dict(both, opt)
    if rank == 0:
        names = {n for n, _ in both.named_parameters()}
        assert set(opt_state["state"]) == names, set(opt_state["state"]) ^ names
        assert all(v["exp_avg"].device.type == "cpu" and v["exp_avg"].dtype == torch.float32
                   for v in opt_state["state"].values())
    else:
        assert opt_state == {}, f"rank {rank} got an optimizer state"
    assert dtypes == [(torch.bfloat16, torch.bfloat16)], f"rank {rank}: block ran in {dtypes}"
    assert time_dtypes == [torch.float32], \
        f"rank {rank}: flow time reached the DiT as {time_dtypes}"
    assert grad_dtypes == {(torch.float32, torch.float32)}, grad_dtypes
    assert abs(loss.item() - fp32_loss.item()) <= 0.05 * abs(fp32_loss.item()), \
        f"rank {rank}: bf16 loss {loss.item()} vs fp32 {fp32_loss.item()}"
    assert all(moved), f"rank {rank}: {moved.count(False)} parameters did not change"


def test_fsdp_frame_parallel_step_matches_unsharded(workers):
    workers.run(_check_fsdp_frame_parallel)


def test_fsdp_mixed_precision_step(workers):
    workers.run(_check_fsdp_mixed_precision, std=0.1)


# --------------------------------------------------------------------------- launch helpers

def _check_launch():
    rank = dist.get_rank()
    env = pdist.init_distributed("cpu")               # the group exists: describes it
    assert env == pdist.DistributedEnv(rank, WORLD, rank, torch.device("cpu"), "gloo"), env
    assert env.distributed and pdist.is_main_process() == (rank == 0)
    mean = pdist.all_reduce_mean(torch.tensor([float(rank), 2.0 * rank]))
    assert torch.equal(mean, torch.tensor([0.5, 1.0])), mean
    x = torch.arange(2 * 6 * 5).reshape(2, 6 * 5)
    assert pdist.frame_range(6) == (3 * rank, 3 * rank + 3)
    assert torch.equal(pdist.shard_frames(x, 1, num_frames=6), x[:, 15 * rank:15 * rank + 15])
    with pytest.raises(ValueError, match="multiple of the frame group"):
        pdist.frame_range(5)
    local = pdist.shard_frames(x, 1, num_frames=6).double().requires_grad_()
    whole = pdist.gather_frames(local, 1)
    assert torch.equal(whole, x.double()), whole
    whole.sum().backward()                               # both ranks use every block
    assert torch.equal(local.grad, torch.full_like(local, WORLD)), local.grad
    y = torch.tensor([rank + 1.0], requires_grad=True)
    total = pdist.all_reduce_sum(y * 3)
    total.backward()
    assert total.item() == 9.0 and y.grad.item() == 3.0, (total, y.grad)


def test_init_distributed_under_torchrun_environment(workers):
    """The ranks joined through ``init_distributed`` (RANK, WORLD_SIZE, LOCAL_RANK,
    MASTER_ADDR, MASTER_PORT); the launch helpers agree with the group."""
    workers.run(_check_launch)


# --------------------------------------------------------------------------- one process

def test_single_process_helpers(monkeypatch):
    """Without torchrun nothing is initialised and every helper is the one-rank identity."""
    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(name, raising=False)
    env = pdist.init_distributed("cpu")
    assert env == pdist.DistributedEnv(0, 1, 0, torch.device("cpu"), None)
    assert not dist.is_initialized() and not env.distributed and pdist.is_main_process()
    x = torch.randn(2, 4, 3)
    assert torch.equal(pdist.shard_frames(x, 1), x) and pdist.frame_range(4) == (0, 4)
    q, k, v = torch.randn(3, 1, 6, 3, 8).unbind(0)
    assert torch.equal(pdist.ulysses_attention(q, k, v, _attend), _attend(q, k, v))
    f, ft = torch.randn(1, 12, 5, dtype=torch.float64), torch.randn(1, 12, 4, dtype=torch.float64)
    ref, _ = ops.latent_3d_repa_loss(f, ft, num_frames=3, spatial_anchors=2, temporal_anchors=5,
                                     generator=torch.Generator().manual_seed(3),
                                     backend="reference")
    got, _ = pdist.frame_parallel_repa_loss(f, ft, num_frames=3, spatial_anchors=2,
                                            temporal_anchors=5,
                                            generator=torch.Generator().manual_seed(3),
                                            backend="reference")
    assert_close("one-rank loss", got, ref, atol=1e-14, rtol=1e-12)
    f[0, 2, 1] = float("nan")
    nan, _ = pdist.frame_parallel_repa_loss(f, ft, num_frames=3, generator=torch.Generator(),
                                            backend="reference")
    assert torch.isnan(nan), "NaN in the features must give a NaN loss"


@pytest.mark.parametrize("dtype, beta", [(torch.float64, 1.0), (torch.float32, 0.0)])
def test_anchor_relation_loss_is_the_relation_loss(dtype, beta):
    """With the anchors' features taken from the rows, it is ``relation_loss``; a part of
    the rows with the full row count gives that part's share of the mean."""
    G, M, K = 3, 11, 4
    f, ft = torch.randn(G, M, 7, dtype=dtype), torch.randn(G, M, 5, dtype=dtype)
    anchors = torch.randint(0, M, (G, K))
    pick = anchors.unsqueeze(-1)
    a, at = f.gather(1, pick.expand(-1, -1, 7)), ft.gather(1, pick.expand(-1, -1, 5))
    ref = ops.relation_loss(f, ft, anchors, beta=beta, backend="reference")
    got = pdist.anchor_relation_loss(f, ft, a, at, beta=beta)
    parts = sum(pdist.anchor_relation_loss(f[:, i:i + 4], ft[:, i:i + 4], a, at, beta=beta,
                                           num_rows=M) for i in range(0, M, 4))
    tol = 1e-14 if dtype == torch.float64 else 1e-6
    assert_close("anchor_relation_loss", got, ref, atol=tol, rtol=tol)
    assert_close("sum of row blocks", parts, ref, atol=tol, rtol=tol)


def test_bad_arguments():
    f, ft = torch.randn(1, 12, 5), torch.randn(1, 12, 4)
    with pytest.raises(TypeError, match="generator"):
        pdist.frame_parallel_repa_loss(f, ft, num_frames=3, generator=None)
    with pytest.raises(ValueError, match="f_teacher requires grad"):
        pdist.frame_parallel_repa_loss(f, ft.requires_grad_(), num_frames=3,
                                       generator=torch.Generator())
    with pytest.raises(ValueError, match="not a multiple"):
        pdist.frame_parallel_repa_loss(f, ft.detach(), num_frames=5, generator=torch.Generator())
    with pytest.raises(ValueError, match="halo"):
        pdist.halo_exchange(f, 0)
    with pytest.raises(TypeError, match="MultiViewDiT"):
        pdist.make_frame_parallel(torch.nn.Linear(2, 2))
    with pytest.raises(TypeError, match="DeviceMesh or a ProcessGroup"):
        pdist.shard_model(torch.nn.Linear(2, 2), "world")
    with pytest.raises(ValueError, match="device_type"):
        pdist.init_distributed("tpu")
