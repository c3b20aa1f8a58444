"""The demo under torchrun: 2 gloo ranks on CPU (frame-parallel DiT and REPA, FSDP2-sharded
parameters) against the same flags in one process.

Each launch is ``python -m torch.distributed.run --standalone --nproc-per-node 2 -m
paiworld.demo`` in a subprocess (one thread per rank; ``--standalone``: a rendezvous on a
port the OS picks, so parallel test runs cannot collide), in its own session so that a hung
launch is killed with its ranks.
"""
import importlib.util
import json
import math
import os
import signal
import subprocess
import sys

import pytest
import torch

from paiworld import demo
from paiworld.data import VIEW_NAMES
from paiworld.nn import MultiViewDiT, MultiViewDiTConfig
from tests.utils import assert_close

pytestmark = pytest.mark.slow  # each test launches torchrun and trains

WORLD = 2
LAUNCH_TIMEOUT_S = 240
STEPS, LR = 2, 2e-3
TINY = ["--steps", str(STEPS), "--lr", str(LR), "--batch-size", "2", "--image-size", "16",
        "--dim", "32", "--depth", "2", "--heads", "2", "--train-clips", "3", "--eval-clips", "1",
        "--sample-steps", "2", "--warmup", "1", "--device", "cpu"]
PLOTS = ({"loss.png", "samples.png"} | {f"samples_{view}.gif" for view in VIEW_NAMES}
         if importlib.util.find_spec("matplotlib") else set())


def _torchrun(argv, cwd) -> subprocess.CompletedProcess:
    """Run the demo on ``WORLD`` ranks with ``argv``; kill the whole launch on a timeout."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone",
           "--nproc-per-node", str(WORLD), "-m", "paiworld.demo", *argv]
    # a rank that crashes prints its Python stacks (faulthandler) for the failure message
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONFAULTHANDLER="1")
    proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=LAUNCH_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        pytest.fail(f"torchrun did not finish in {LAUNCH_TIMEOUT_S}s\nstdout:\n{out}\n"
                    f"stderr:\n{err}")
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


# Float32 rounding is all that differs: the 2-rank run adds the flow loss's squared errors
# per rank, then over the ranks; computes REPA's temporal term against the gathered anchors in
# plain PyTorch (one process: the op's backend); and sums the parameter gradients by FSDP
# reduce-scatter. Each loss is a few float32 ulps from the one-process one (measured: at most
# 1.2e-7 relative at both steps, samples 9e-8). AdamW steps a weight by
# lr * m / (sqrt(v) + eps): rounding barely moves that for a gradient well above eps, but a
# gradient near eps amplifies it, so a weight's difference is bounded by its steps (~lr each),
# not by the gradients' error (measured after 2 steps: 2.7e-6, 0.14% of lr, in the REPA
# projector). AdamW barely sees a gradient's scale, so the optimizer's moments, sums of the
# (clipped) gradients, are checked too: against each tensor's largest entry they differ by
# 1e-5 (summation order, step 2's gradients at rounding-different weights), while averaging
# the ranks' gradient parts instead of summing them is off by 0.5 there.
# Checked: losses and sample scores to 1e-5 relative, weights to 1% of lr, moments to 1e-3.
LOSS_RTOL = 1e-5
WEIGHT_ATOL = 0.01 * LR
MOMENT_RTOL = 1e-3


@pytest.mark.parametrize("flags", [
    # rank 0 holds frames 0-1 (frame 0 clean context), rank 1 frames 2-3
    ["--frames", "4"],
    # rank 0 holds only the context frame (no flow-loss share), rank 1 the generated one
    ["--frames", "2", "--no-repa", "--no-cross-view"],
], ids=["frames4-repa-cross-view", "frames2-context-on-rank0-no-repa"])
def test_two_rank_run_equals_one_process(flags, tmp_path):
    argv = TINY + flags
    cwd = tmp_path / "launch"
    cwd.mkdir()
    run = _torchrun(argv, cwd)              # no --out: rank 0 alone creates runs/<timestamp>
    assert run.returncode == 0, f"torchrun exited {run.returncode}\nstdout:\n{run.stdout}\n" \
                                f"stderr:\n{run.stderr}"

    assert [p.name for p in cwd.iterdir()] == ["runs"], list(cwd.iterdir())
    run_dirs = list((cwd / "runs").iterdir())
    assert len(run_dirs) == 1, f"expected one run directory (rank 0's), got {run_dirs}"
    written = {p.name for p in run_dirs[0].iterdir()}
    assert written == {"checkpoint.pt", "metrics.json"} | PLOTS, written
    for line in (f"trained {STEPS} steps", "cross-view consistency", f"{STEPS}/{STEPS} loss",
                 f"x {WORLD} ranks"):
        assert run.stdout.count(line) == 1, f"{line!r} printed {run.stdout.count(line)} " \
                                            f"times (rank 0 alone prints)\n{run.stdout}"

    single = demo.main(argv + ["--quiet", "--out", str(tmp_path / "single")])
    with open(run_dirs[0] / "metrics.json") as f:
        metrics = json.load(f)
    with open(single["metrics"]) as f:
        reference = json.load(f)
    assert metrics["summary"]["world_size"] == WORLD and single["world_size"] == 1
    history, ref_history = metrics["history"], reference["history"]
    assert history.keys() == ref_history.keys()
    assert history["step"] == list(range(1, STEPS + 1))
    for key in history.keys() - {"step", "lr"}:
        for step, (got, want) in enumerate(zip(history[key], ref_history[key]), 1):
            assert math.isclose(got, want, rel_tol=LOSS_RTOL, abs_tol=1e-7), \
                f"{key} at step {step}: 2 ranks {got}, 1 process {want}"
    assert history["lr"] == ref_history["lr"]
    for key in ("final_loss", "sample_l1", "consistency_samples"):
        got, want = metrics["summary"][key], single[key]
        assert math.isclose(got, want, rel_tol=LOSS_RTOL), \
            f"{key}: 2 ranks {got}, 1 process {want}"

    ckpt = torch.load(run_dirs[0] / "checkpoint.pt", map_location="cpu", weights_only=True)
    ref_ckpt = torch.load(single["checkpoint"], map_location="cpu", weights_only=True)
    model = MultiViewDiT(MultiViewDiTConfig(**ckpt["model_config"]))
    model.load_state_dict(ckpt["model"])                 # whole tensors, unwrapped names
    for part in ("model", "repa"):
        if ref_ckpt[part] is None:
            assert ckpt[part] is None, f"{part} saved without --repa"
            continue
        assert ckpt[part].keys() == ref_ckpt[part].keys()
        for name, want in ref_ckpt[part].items():
            assert_close(f"{part} {name} after {STEPS} steps", ckpt[part][name], want,
                         atol=WEIGHT_ATOL)
    state, ref_state = ckpt["optimizer"]["state"], ref_ckpt["optimizer"]["state"]
    assert state.keys() == ref_state.keys() and len(state) > 0
    for name, ref_moments in ref_state.items():
        for moment in ("exp_avg", "exp_avg_sq"):
            want = ref_moments[moment]
            assert_close(f"optimizer {name} {moment}", state[name][moment], want,
                         atol=MOMENT_RTOL * want.abs().max().item())
    assert ckpt["scheduler"] == ref_ckpt["scheduler"]


def test_frames_not_divisible_by_ranks_is_a_clear_error(tmp_path):
    run = _torchrun(TINY + ["--frames", "3", "--out", str(tmp_path / "run")], tmp_path)
    assert run.returncode != 0
    assert "--frames (3) must be a multiple of the number of processes (2" in run.stderr, \
        run.stderr
    assert not (tmp_path / "run").exists(), "nothing is written before the check"


@pytest.mark.parametrize("argv, world_size, message", [
    (["--frames", "4", "--heads", "3", "--dim", "48"], 2, "--heads (3) must be a multiple of "
                                                          "the number of processes (2"),
    (["--frames", "6", "--heads", "4", "--dim", "64"], 4, "--frames (6) must be a multiple of "
                                                          "the number of processes (4"),
    (["--frames", "6", "--heads", "3", "--dim", "48"], 3, None),
])
def test_frames_and_heads_must_split_over_the_ranks(argv, world_size, message, capsys):
    args = demo.parse_args(argv + ["--device", "cpu"])
    if message is None:
        demo._check_world_size(args, world_size)
        return
    with pytest.raises(SystemExit) as err:
        demo._check_world_size(args, world_size)
    assert err.value.code == 2
    assert message in capsys.readouterr().err
