"""The training demo (``python -m paiworld.demo``): a tiny run end to end, its flags, its loss,
its progress bars, data cache, ``--resume``, ``sample`` sub-command, GIFs and warm-up."""
from __future__ import annotations

import importlib
import importlib.util
import json
import math
import os
import sys

import pytest
import torch

from paiworld import demo
from paiworld.data import VIEW_NAMES
from paiworld.demo import cli as demo_cli
from paiworld.nn import Cameras, MultiViewDiT, MultiViewDiTConfig, flow_matching_loss

demo_main_module = importlib.import_module("paiworld.demo.__main__")

TINY = ["--steps", "3", "--batch-size", "2", "--frames", "2", "--image-size", "16",
        "--dim", "32", "--depth", "2", "--heads", "2", "--train-clips", "3",
        "--eval-clips", "1", "--sample-steps", "2", "--warmup", "1", "--device", "cpu",
        "--quiet"]

HAS_MATPLOTLIB = importlib.util.find_spec("matplotlib") is not None
HAS_PIL = importlib.util.find_spec("PIL") is not None


@pytest.fixture(autouse=True)
def data_cache(tmp_path_factory, monkeypatch):
    """Every test caches the demo's data in a fresh directory of its own, not the user's."""
    directory = tmp_path_factory.mktemp("data-cache")
    monkeypatch.setattr(demo.cache, "default_cache_dir", lambda: str(directory))
    return directory


def _without(argv, *flags):
    """``argv`` without the valued ``flags`` and their values."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a in flags:
            skip = True
        else:
            out.append(a)
    return out


def _no_figures(monkeypatch):
    """Skip the PNGs and GIFs (as without matplotlib and PIL): runs that do not check them."""
    monkeypatch.setattr(demo.plots, "_load_pyplot", lambda: None)
    monkeypatch.setattr(demo.plots, "_load_pil_image", lambda: None)


def test_tiny_run_writes_checkpoint_metrics_and_plots(tmp_path, capsys):
    out = tmp_path / "run"
    summary = demo.main(TINY + ["--out", str(out)])
    printed = capsys.readouterr()
    assert printed.out == "" and "%|" not in printed.err, "--quiet shows no log and no bars"
    assert summary["out_dir"] == str(out)
    for key in ("final_loss", "final_flow", "final_repa_spatial", "final_repa_temporal",
                "consistency_samples", "consistency_ground_truth", "sample_l1",
                "tokens_per_second"):
        assert math.isfinite(summary[key]), f"{key} = {summary[key]}"
    assert summary["final_loss"] == pytest.approx(
        summary["final_flow"] + 0.5 * (summary["final_repa_spatial"]
                                       + summary["final_repa_temporal"]), rel=1e-5)
    assert summary["consistency_ground_truth"] < 0.05

    ckpt = torch.load(summary["checkpoint"], map_location="cpu", weights_only=True)
    assert {"model", "repa", "optimizer", "scheduler", "model_config", "codec"} <= set(ckpt)
    model = MultiViewDiT(MultiViewDiTConfig(**ckpt["model_config"]))
    model.load_state_dict(ckpt["model"])
    assert ckpt["model_config"]["repa_layer"] is not None
    assert len(ckpt["optimizer"]["state"]) > 0, "the optimizer state must be saved after steps"
    assert ckpt["step"] == 3 and ckpt["history"]["step"] == [1, 2, 3]
    assert set(ckpt["rng"]) == {"step", "index"}

    with open(summary["metrics"]) as f:
        metrics = json.load(f)
    assert metrics["history"]["step"] == [1, 2, 3]
    assert len(metrics["history"]["repa_temporal"]) == 3
    assert metrics["summary"]["checkpoint"] == summary["checkpoint"]

    if HAS_MATPLOTLIB:
        for key in ("loss_plot", "samples_plot"):
            with open(summary[key], "rb") as f:
                assert f.read(8) == b"\x89PNG\r\n\x1a\n", f"{key} is not a PNG"
    else:
        assert summary["loss_plot"] is None and summary["samples_plot"] is None
    if HAS_PIL:
        _check_gifs(summary["sample_gifs"], out, clips=1, frames=2, size=16, context=1)


def _check_gifs(paths, out_dir, *, clips, frames, size, context):
    """One looping GIF per view next to the PNGs: a frame per clip frame, each clip's truth and
    sample side by side, split by a blue line on context frames and a white one after."""
    from PIL import Image

    assert paths == [str(out_dir / f"samples_{v}.gif") for v in VIEW_NAMES]
    scale = -(-128 // size)
    for path in paths:
        with Image.open(path) as gif:
            assert gif.format == "GIF" and gif.n_frames == frames, (path, gif.n_frames)
            assert gif.size == ((2 * size + 1) * scale, (clips * (size + 1) - 1) * scale)
            for f in range(frames):
                gif.seek(f)
                r, g, b = gif.convert("RGB").getpixel((size * scale, 0))
                if f < context:
                    assert b > 200 and r < 120, (path, f, (r, g, b))
                else:
                    assert min(r, g, b) > 230, (path, f, (r, g, b))


class _RecordingBar:
    """A stand-in for ``tqdm.tqdm`` that records what the demo shows."""

    def __init__(self, made, total, initial=0, desc=None, unit="it", **kwargs):
        self.total, self.n, self.desc, self.unit, self.kwargs = total, initial, desc, unit, kwargs
        self.postfixes, self.closed = [], False
        made.append(self)

    def update(self, n=1):
        self.n += n

    def set_postfix_str(self, s="", refresh=True):
        self.postfixes.append(s)

    def close(self):
        self.closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def test_ablation_run_without_cross_view_repa_or_matplotlib(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(demo.plots, "_load_pyplot", lambda: None)  # as if matplotlib were missing
    monkeypatch.setattr(demo.plots, "_load_pil_image", lambda: None)  # and PIL
    bars = []
    monkeypatch.setattr(demo.console, "_load_tqdm",
                        lambda: lambda *a, **kw: _RecordingBar(bars, *a, **kw))
    argv = [a for a in TINY if a != "--quiet"] + ["--no-cross-view", "--no-repa",
                                                  "--context-frames", "0",
                                                  "--out", str(tmp_path)]
    summary = demo.main(argv)
    # rendering (3 training + 1 held-out clips), training (3 steps), sampling (2 Euler steps)
    assert [(b.desc, b.unit, b.total, b.n, b.closed) for b in bars] == [
        ("render", "clip", 4, 4, True), ("train", "step", 3, 3, True),
        ("sample", "step", 2, 2, True)]
    assert all(b.kwargs["file"] is sys.stderr and b.kwargs["leave"] is False for b in bars)
    train_bar = bars[1]
    assert len(train_bar.postfixes) == 3
    for part in ("loss ", "flow ", "| lr 2.00e-03 |", "k tok/s"):
        assert part in train_bar.postfixes[0], train_bar.postfixes[0]
    assert summary["final_repa_spatial"] is None and summary["final_repa_temporal"] is None
    assert summary["final_loss"] == pytest.approx(summary["final_flow"])
    ckpt = torch.load(summary["checkpoint"], map_location="cpu", weights_only=True)
    assert ckpt["model_config"]["cross_view_layers"] == ()
    assert ckpt["model_config"]["spatial_concat_period"] == 0
    assert ckpt["repa"] is None
    printed = capsys.readouterr()
    assert printed.out.count("step 3/3 loss ") == 1 and "tok/s" in printed.out, \
        "the last step's values stay as a line"
    assert "cross-view consistency" in printed.out and "ground truth" in printed.out
    assert summary["loss_plot"] is None and summary["samples_plot"] is None
    assert "matplotlib is not installed" in printed.err and "PIL is not installed" in printed.err
    assert summary["sample_gifs"] is None
    assert not list(tmp_path.glob("*.png")) and not list(tmp_path.glob("*.gif"))
    assert (tmp_path / "checkpoint.pt").exists() and (tmp_path / "metrics.json").exists()


@pytest.mark.parametrize("argv, message", [
    (["--steps", "0"], "--steps: must be >= 1"),
    (["--batch-size", "two"], "--batch-size: expected an integer"),
    (["--image-size", "20"], "multiple of 8"),
    (["--image-size", "8"], "--image-size: must be >= 16"),
    (["--dim", "30", "--heads", "4"], "multiple of --heads"),
    (["--dim", "24", "--heads", "4"], "multiple of 4 and at least 8"),
    (["--frames", "2", "--context-frames", "2"], "at least one frame"),
    (["--lr", "-1"], "--lr: must be a positive"),
    (["--warmup", "-1"], "--warmup: must be >= 0"),
    (["--device", "tpu"], "invalid choice"),
    (["--preset", "tpu"], "--preset: invalid choice"),
    (["--preset", "gpu", "--context-frames", "8"], "at least one frame"),
    (["--no-such-flag"], "unrecognized arguments"),
])
def test_bad_flags_exit_with_a_message(argv, message, capsys):
    with pytest.raises(SystemExit) as err:
        demo.parse_args(argv)
    assert err.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-CUDA message")
def test_cuda_without_cuda_is_a_clear_error(capsys):
    with pytest.raises(SystemExit):
        demo.parse_args(["--device", "cuda"])
    assert "CUDA is not available" in capsys.readouterr().err


def test_default_device_and_run_dir(tmp_path, monkeypatch):
    args = demo.parse_args([])
    assert args.device == ("cuda" if torch.cuda.is_available() else "cpu")
    assert args.cross_view and args.repa
    monkeypatch.chdir(tmp_path)
    first, second = demo._run_dir(None), demo._run_dir(None)
    assert first != second and all(os.path.isdir(p) for p in (first, second))
    assert os.path.dirname(first) == "runs"


def test_presets_set_sizes_and_explicit_flags_win():
    """``--preset gpu`` sets its sizes (and passes the cross-checks); a flag given explicitly
    overrides the preset, in either order; ``cpu`` is the parser's defaults."""
    from paiworld.demo.cli import PRESETS

    assert vars(demo.parse_args(["--preset", "cpu"])) == vars(demo.parse_args([]))
    gpu = demo.parse_args(["--preset", "gpu"])
    for name, value in PRESETS["gpu"].items():
        assert getattr(gpu, name) == value, f"--preset gpu: {name} = {getattr(gpu, name)}"
    for argv in (["--preset", "gpu", "--steps", "7"], ["--steps", "7", "--preset", "gpu"]):
        args = demo.parse_args(argv)
        assert args.steps == 7 and args.dim == PRESETS["gpu"]["dim"], argv


def test_lr_schedule_warms_up_then_decays():
    total, warmup = 100, 10
    factors = [demo.lr_factor(s, warmup, total) for s in range(total)]
    assert factors[0] == pytest.approx(0.1)
    assert factors[warmup - 1] == pytest.approx(1.0)
    assert all(a < b for a, b in zip(factors[:warmup - 1], factors[1:warmup]))
    assert all(a >= b for a, b in zip(factors[warmup:], factors[warmup + 1:]))
    assert demo.lr_factor(total, warmup, total) == pytest.approx(0.1)
    assert demo.lr_factor(0, 0, total) == pytest.approx(1.0)


def _tiny_model_inputs(B=2, V=3, C=12, T=3, h=4, w=4):
    torch.manual_seed(0)
    config = MultiViewDiTConfig(latent_channels=C, patch_size=1, dim=32, depth=2, num_heads=2,
                                cross_view_layers=(1,), spatial_concat_period=0, text_dim=5,
                                time_embed_dim=16, repa_layer=0)
    model = MultiViewDiT(config)
    # Non-zero output layer so the velocity depends on the input.
    torch.nn.init.normal_(model.final_linear.weight, std=0.1)
    K = torch.tensor([[4.0, 0, 2], [0, 4.0, 2], [0, 0, 1]]).expand(B, T, V, 3, 3)
    R = torch.eye(3).expand(B, T, V, 3, 3)
    t = torch.tensor([0.0, 0.0, 1.0]).expand(B, T, V, 3)
    kwargs = dict(text=torch.randn(B, 5), cameras=Cameras(K, R, t, (h, w)))
    return model, torch.randn(B, V, C, T, h, w), kwargs


def test_context_flow_loss_without_context_is_flow_matching_loss():
    model, z0, kwargs = _tiny_model_inputs()
    ours = demo.context_flow_loss(model, z0, context_frames=0,
                                  generator=torch.Generator().manual_seed(5), **kwargs)
    theirs = flow_matching_loss(model, z0, generator=torch.Generator().manual_seed(5), **kwargs)
    torch.testing.assert_close(ours, theirs, rtol=1e-6, atol=0)


def test_context_frames_are_clean_inputs_and_out_of_the_loss():
    model, z0, kwargs = _tiny_model_inputs()
    seen = {}

    def spy(z, s, **kw):
        seen["z"] = z
        out = model(z, s, **kw)
        seen["v"] = out
        out.retain_grad()
        return out

    loss = demo.context_flow_loss(spy, z0, context_frames=1,
                                  generator=torch.Generator().manual_seed(1), **kwargs)
    assert torch.equal(seen["z"][:, :, :, :1], z0[:, :, :, :1]), "context frames must be clean"
    assert not torch.equal(seen["z"][:, :, :, 1:], z0[:, :, :, 1:]), "other frames are noised"
    loss.backward()
    grad = seen["v"].grad
    assert grad[:, :, :, :1].abs().max() == 0, "context frames must not enter the loss"
    assert grad[:, :, :, 1:].abs().max() > 0


# --- progress bars without tqdm --------------------------------------------------------------

def test_without_tqdm_the_run_shows_no_bars_and_says_so_once(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "tqdm", None)   # import tqdm raises ImportError
    monkeypatch.setattr(demo.console, "_NOTED", set())
    _no_figures(monkeypatch)
    argv = [a for a in TINY if a != "--quiet"] + ["--no-repa", "--out", str(tmp_path)]
    summary = demo.main(argv)
    printed = capsys.readouterr()
    assert printed.err.count("tqdm is not installed") == 1, printed.err
    assert "%|" not in printed.err
    assert printed.out.count("step 3/3 loss ") == 1, printed.out
    assert math.isfinite(summary["final_loss"])
    assert isinstance(demo.console.progress(3, True, "x", "it"), demo.console._NoBar)
    assert "tqdm" not in capsys.readouterr().err, "the note is printed once per process"


def test_progress_is_a_tqdm_bar_on_stderr_or_nothing(capsys):
    tqdm = pytest.importorskip("tqdm")
    with demo.console.progress(5, True, "render", "clip", initial=2) as bar:
        assert isinstance(bar, tqdm.tqdm) and bar.total == 5 and bar.n == 2
        bar.update(3)
    printed = capsys.readouterr()
    assert printed.out == "" and "render:" in printed.err and "2/5" in printed.err
    assert isinstance(demo.console.progress(5, False, "render", "clip"), demo.console._NoBar)


# --- the data cache ---------------------------------------------------------------------------

def _counting(monkeypatch, module, name):
    calls = []
    real = getattr(module, name)

    def counted(*args, **kwargs):
        calls.append(args)
        return real(*args, **kwargs)

    monkeypatch.setattr(module, name, counted)
    return calls


def _assert_same_data(got, want):
    for part in ("train", "held_out"):
        assert got[part].keys() == want[part].keys(), part
        for key in want[part]:
            assert torch.equal(got[part][key], want[part][key]), f"{part}/{key}"
    assert got["codec"].scale == want["codec"].scale


def test_a_second_build_loads_the_cache_and_equals_the_render(data_cache, monkeypatch):
    renders = _counting(monkeypatch, demo.clips, "_render_pool")
    teachers = _counting(monkeypatch, demo.clips, "_teacher_features")
    args = demo.parse_args(TINY)
    first = demo._build_data(args, torch.device("cpu"))
    assert (len(renders), len(teachers)) == (2, 1)          # training pool, held-out, features
    assert first["cached"] == {"clips": None, "teacher": None}
    assert sorted(p.name.split("-")[0] for p in data_cache.iterdir()) == ["clips", "teacher"]
    second = demo._build_data(args, torch.device("cpu"))
    assert (len(renders), len(teachers)) == (2, 1), "the second build must load, not render"
    assert all(os.path.dirname(p) == str(data_cache) for p in second["cached"].values())
    _assert_same_data(second, first)
    # The conditioning is rebuilt from the cached clips: other context frames still hit.
    third = demo._build_data(demo.parse_args(TINY + ["--context-frames", "0"]), "cpu")
    assert len(renders) == 2 and third["train"]["cond"].shape[2] < first["train"]["cond"].shape[2]
    # Without REPA the clips are shared and no features are computed.
    assert demo._build_data(demo.parse_args(TINY + ["--no-repa"]), "cpu")["cached"] == {
        "clips": second["cached"]["clips"], "teacher": None}
    assert (len(renders), len(teachers)) == (2, 1)
    # --no-cache renders and writes nothing.
    files = set(data_cache.iterdir())
    demo._build_data(demo.parse_args(TINY + ["--no-cache"]), "cpu")
    assert len(renders) == 4 and set(data_cache.iterdir()) == files


@pytest.mark.parametrize("flags", [["--seed", "1"], ["--train-clips", "2"], ["--eval-clips", "2"],
                                   ["--frames", "3"], ["--image-size", "24"]],
                         ids=lambda f: f[0])
def test_every_data_setting_has_its_own_cache_entry(flags, monkeypatch):
    renders = _counting(monkeypatch, demo.clips, "_render_pool")
    demo._build_data(demo.parse_args(TINY), "cpu")
    other = demo._build_data(demo.parse_args(TINY + flags), "cpu")
    assert len(renders) == 4 and other["cached"] == {"clips": None, "teacher": None}


def _truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 2])


def _garbage(path):
    path.write_bytes(b"not a torch file" * 64)


def _tamper(path):
    blob = torch.load(path, weights_only=True)
    blob["tensors"]["train/rgb"][0, 0, 0, 0, 0, 0] += 0.5   # the stored checksum is stale now
    torch.save(blob, path)


def _other_key(path):
    blob = torch.load(path, weights_only=True)
    blob["key"] = "0" * 24
    torch.save(blob, path)


@pytest.mark.parametrize("damage", [_truncate, _garbage, _tamper, _other_key],
                         ids=["truncated", "garbage", "tampered", "other-key"])
def test_a_damaged_cache_file_is_rendered_again_with_a_warning(damage, data_cache, capsys,
                                                               monkeypatch):
    renders = _counting(monkeypatch, demo.clips, "_render_pool")
    args = demo.parse_args(TINY)
    first = demo._build_data(args, "cpu")
    (clips_file,) = data_cache.glob("clips-*.pt")
    damage(clips_file)
    again = demo._build_data(args, "cpu")
    err = capsys.readouterr().err
    assert "warning: ignoring the unusable data cache file" in err and str(clips_file) in err
    assert len(renders) == 4 and again["cached"]["clips"] is None
    _assert_same_data(again, first)
    third = demo._build_data(args, "cpu")                    # rewritten whole
    assert third["cached"]["clips"] == str(clips_file) and "warning" not in capsys.readouterr().err
    assert not list(data_cache.glob(".*tmp")), "no temporary file is left behind"


def test_a_failed_cache_write_keeps_the_old_file_and_warns(tmp_path, capsys, monkeypatch):
    built = {"x": torch.arange(4.0)}
    tensors, path = demo.cache.load_or_build(str(tmp_path), "k", {"a": 1}, lambda: built)
    assert path is None and torch.equal(tensors["x"], built["x"])
    (stored,) = tmp_path.glob("k-*.pt")
    before = stored.read_bytes()

    def failing_save(obj, f):
        with open(f, "wb") as handle:
            handle.write(b"partial")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(demo.cache.torch, "save", failing_save)
    with pytest.raises(OSError):
        demo.cache.atomic_save({"y": 1}, str(stored))
    assert stored.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == [stored.name]
    tensors, path = demo.cache.load_or_build(str(tmp_path / "new"), "k", {"a": 1}, lambda: built)
    assert path is None and torch.equal(tensors["x"], built["x"])
    assert "could not write the data cache file" in capsys.readouterr().err


# --- --resume -------------------------------------------------------------------------------

def _load(path):
    return torch.load(path, map_location="cpu", weights_only=True)


def test_a_run_resumed_at_step_2_equals_an_uninterrupted_run_of_4(tmp_path, monkeypatch):
    """The checkpoint carries the model, REPA, optimizer and both generators: 2 steps, then
    --resume to --steps 4, give the losses, weights and moments of 4 steps in one go."""
    _no_figures(monkeypatch)
    base = _without(TINY, "--steps")
    whole = demo.main(base + ["--steps", "4", "--out", str(tmp_path / "whole")])
    demo.main(base + ["--steps", "2", "--out", str(tmp_path / "half")])
    resumed = demo.main(["--resume", str(tmp_path / "half"), "--steps", "4", "--quiet",
                         "--out", str(tmp_path / "resumed")])
    assert resumed["resumed_from"] == 2 and whole["resumed_from"] is None
    with open(whole["metrics"]) as f, open(resumed["metrics"]) as g:
        want, got = json.load(f)["history"], json.load(g)["history"]
    assert got["step"] == [1, 2, 3, 4] and got["lr"] == pytest.approx(want["lr"], rel=1e-12)
    for key in ("loss", "flow", "repa_spatial", "repa_temporal"):
        assert got[key] == pytest.approx(want[key], rel=1e-6, abs=1e-7), key
    a, b = _load(whole["checkpoint"]), _load(resumed["checkpoint"])
    for part in ("model", "repa"):
        for name, tensor in a[part].items():
            torch.testing.assert_close(b[part][name], tensor, rtol=1e-5, atol=1e-7)
    for name, moments in a["optimizer"]["state"].items():
        for key, value in moments.items():
            torch.testing.assert_close(b["optimizer"]["state"][name][key], value, rtol=1e-5,
                                       atol=1e-9)
    for name in ("step", "index"):
        assert torch.equal(a["rng"][name], b["rng"][name]), name
    assert b["step"] == 4 and b["scheduler"]["last_epoch"] == a["scheduler"]["last_epoch"] == 4
    assert resumed["consistency_samples"] == pytest.approx(whole["consistency_samples"],
                                                           rel=1e-5)


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """A 2-step tiny run with the default (automatic) warm-up, without figures."""
    out = tmp_path_factory.mktemp("trained") / "run"
    argv = _without(TINY, "--steps", "--warmup") + ["--steps", "2", "--out", str(out),
             "--cache-dir", str(tmp_path_factory.mktemp("trained-cache"))]
    with pytest.MonkeyPatch.context() as mp:
        _no_figures(mp)
        summary = demo.main(argv)
    return out, summary


def test_resume_takes_the_checkpoints_flags_and_derives_its_warmup(trained_run):
    out, summary = trained_run
    assert summary["warmup"] == 1
    args = demo.parse_args(["--resume", str(out), "--steps", "100"])
    assert args.resume == str(out / "checkpoint.pt")
    assert (args.dim, args.frames, args.train_clips, args.device) == (32, 2, 3, "cpu")
    assert args.warmup == 5 and args.auto_warmup, "an automatic warm-up follows the new --steps"
    args = demo.parse_args(["--resume", str(out / "checkpoint.pt"), "--steps", "100",
                            "--warmup", "7", "--lr", "1e-3", "--batch-size", "3", "--dim", "32"])
    assert (args.warmup, args.lr, args.batch_size) == (7, 1e-3, 3)


@pytest.mark.parametrize("flags, message", [
    (["--dim", "64", "--heads", "2"], "--dim 64 does not match the checkpoint (--dim 32)"),
    (["--no-repa"], "--no-repa does not match the checkpoint (--repa)"),
    (["--frames", "4"], "--frames 4 does not match the checkpoint (--frames 2)"),
    (["--seed", "1"], "--seed 1 does not match"),
    (["--image-size", "24"], "--image-size 24 does not match"),
    (["--preset", "gpu"], "--preset gpu does not match"),
    (["--steps", "2"], "--steps (2) must be larger than the checkpoint's step (2)"),
    ([], "--steps (2) must be larger than the checkpoint's step (2)"),
])
def test_resume_flags_that_change_the_model_or_data_must_match(flags, message, trained_run,
                                                               capsys):
    with pytest.raises(SystemExit) as err:
        demo.parse_args(["--resume", str(trained_run[0])] + flags)
    assert err.value.code == 2
    assert message in capsys.readouterr().err


def test_resume_of_a_missing_or_damaged_checkpoint_is_a_clear_error(tmp_path, capsys):
    with pytest.raises(SystemExit):
        demo.parse_args(["--resume", str(tmp_path / "nowhere")])
    assert "--resume" in capsys.readouterr().err
    damaged = tmp_path / "checkpoint.pt"
    damaged.write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(SystemExit):
        demo.parse_args(["--resume", str(tmp_path)])
    assert f"cannot read {damaged}" in capsys.readouterr().err


def test_resume_runs_in_one_process_only(trained_run, capsys):
    args = demo.parse_args(["--resume", str(trained_run[0]), "--steps", "4"])
    demo._check_world_size(args, 1)
    with pytest.raises(SystemExit):
        demo._check_world_size(args, 2)
    assert "--resume continues a run in one process" in capsys.readouterr().err


# --- the sample sub-command -------------------------------------------------------------------

def test_sample_command_reproduces_the_runs_samples_and_writes_its_files(trained_run, tmp_path):
    out, summary = trained_run
    again = demo_main_module.entry(["sample", str(out), "--out", str(tmp_path / "same"),
                                    "--device", "cpu", "--quiet"])
    for key in ("consistency_samples", "consistency_ground_truth", "sample_l1"):
        assert again[key] == pytest.approx(summary[key], rel=1e-6), key
    assert (again["clips"], again["sample_steps"], again["seed"], again["step"]) == (1, 2, 0, 2)
    with open(again["scores"]) as f:
        assert json.load(f)["consistency_samples"] == again["consistency_samples"]
    if HAS_MATPLOTLIB:
        with open(again["samples_plot"], "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    if HAS_PIL:
        _check_gifs(again["sample_gifs"], tmp_path / "same", clips=1, frames=2, size=16,
                    context=1)
    other = demo.sample_main([str(out / "checkpoint.pt"), "--clips", "2", "--seed", "5",
                              "--sample-steps", "3", "--out", str(tmp_path / "other"),
                              "--quiet"])
    assert (other["clips"], other["sample_steps"], other["seed"]) == (2, 3, 5)
    assert other["consistency_ground_truth"] != summary["consistency_ground_truth"]
    if HAS_PIL:
        _check_gifs(other["sample_gifs"], tmp_path / "other", clips=2, frames=2, size=16,
                    context=1)


def test_sample_command_default_out_is_a_new_directory_in_the_run(trained_run, monkeypatch):
    _no_figures(monkeypatch)
    out, _ = trained_run
    first = demo.sample_main([str(out), "--quiet"])
    second = demo.sample_main([str(out), "--quiet"])
    assert first["out_dir"] != second["out_dir"]
    for s in (first, second):
        assert os.path.dirname(s["out_dir"]) == str(out)
        assert os.path.basename(s["out_dir"]).startswith("sample-")


@pytest.mark.parametrize("argv, env, message", [
    (["/no/such/run"], {}, "no checkpoint at /no/such/run"),
    (["RUN", "--clips", "0"], {}, "--clips: must be >= 1"),
    (["RUN"], {"WORLD_SIZE": "2"}, "sample runs in one process"),
], ids=["missing", "bad-flag", "torchrun"])
def test_sample_command_errors_exit_with_a_message(argv, env, message, trained_run, capsys,
                                                   monkeypatch):
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    argv = [str(trained_run[0]) if a == "RUN" else a for a in argv]
    with pytest.raises(SystemExit) as err:
        demo.sample_main(argv)
    assert err.value.code == 2
    assert message in capsys.readouterr().err


def test_entry_point_dispatches_sample_and_keeps_training_argv(monkeypatch):
    calls = []
    monkeypatch.setattr(demo_main_module, "main", lambda argv: calls.append(("train", argv)))
    monkeypatch.setattr(demo_main_module.sample, "main",
                        lambda argv: calls.append(("sample", argv)))
    demo_main_module.entry(["--steps", "3"])
    demo_main_module.entry([])
    demo_main_module.entry(["sample", "runs/x", "--clips", "2"])
    demo_main_module.entry(["--out", "sample"])
    assert calls == [("train", ["--steps", "3"]), ("train", []),
                     ("sample", ["runs/x", "--clips", "2"]), ("train", ["--out", "sample"])]
    assert "python -m paiworld.demo sample" in demo.build_parser().format_help()
    assert "RUN_DIR_OR_CHECKPOINT" in demo.build_sample_parser().format_help()


# --- the warm-up ------------------------------------------------------------------------------

@pytest.mark.parametrize("argv, warmup, auto", [
    ([], 15, True),
    (["--steps", "1000"], 50, True),
    (["--steps", "10"], 1, True),
    (["--steps", "1"], 1, True),
    (["--warmup", "7"], 7, False),
    (["--warmup", "0"], 0, False),
    (["--preset", "gpu"], 150, True),
    (["--preset", "gpu", "--steps", "400"], 20, True),
    (["--preset", "gpu", "--warmup", "200"], 200, False),
])
def test_warmup_is_5_percent_of_the_steps_unless_given(argv, warmup, auto):
    args = demo.parse_args(argv)
    assert (args.warmup, args.auto_warmup) == (warmup, auto)
    assert demo.default_warmup(args.steps) == max(1, args.steps // 20)
    assert "warmup" not in demo_cli.PRESETS["gpu"]


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_clips_render_on_cuda_and_return_to_the_cpu():
    from paiworld.data import SceneConfig

    cfg = SceneConfig(image_size=16, frames=2)
    on_cuda = demo.clips._held_out_clips(2, cfg, 0, torch.device("cuda"))
    on_cpu = demo.clips._held_out_clips(2, cfg, 0, torch.device("cpu"))
    for key, want in on_cpu.items():
        got = on_cuda[key]
        assert got.device.type == "cpu", key
        if want.is_floating_point():
            # A ray grazing an edge may hit another primitive on either device.
            off = ((got - want).abs() > 1e-4).float().mean().item()
            assert off < 0.01, f"{key}: {off:.2%} of the values differ by more than 1e-4"
        else:
            assert torch.equal(got, want), key
