"""The benchmark suite's own logic on the CPU: the speed-up baseline of a group, the training
step's FLOP count and kernel breakdown rules, one quick training-step case run, the masked
attention and RMSNorm + RoPE peers computing one thing each, the two-tree comparison's pairing
of rounds, and the backward tune tool's rounds, choice of rows and fit check."""
import dataclasses
import json

import pytest
import torch

from benchmarks import bench_attention_masks, bench_qk_norm_rope, bench_train_step, compare
from benchmarks.harness import Case, baseline_of, format_markdown, run_cases



def test_train_step_kernel_categories():
    """The breakdown's name rules on kernel names the step launches."""
    expected = {
        "attention_fwd_kernel": "attention fwd", "attention_dkdv_kernel": "attention bwd",
        "cudnn_generated_fort_native_sdpa_sm90_flash_fprop_wgmma_f16": "attention fwd",
        "cudnn_generated_fort_native_sdpa_sm90_flash_bprop_wgmma_f16": "attention bwd",
        "flash_bwd_dq_dk_dv_loop_seqk_parallel_kernel": "attention bwd",
        "sm90_xmma_gemm_bf16bf16_bf16f32_f32_tn_n_tilesize128x128x64": "matmul",
        "nvjet_tst_128x256_64x4_1x2_h_bz_coopA_TNT": "matmul",
        "attention_bwd_dkdv_kernel": "attention bwd", "attention_bwd_dq_kernel": "attention bwd",
        "attention_fwd_ws_kernel": "attention fwd",
        "attention_fwd_persistent_kernel": "attention fwd",
        "sm80_xmma_fprop_implicit_gemm_indexed_bf16": "REPA projector conv",
        "relation_loss_kernel": "REPA relation loss",
        "geo_rope_kernel": "RoPE", "rope_kernel": "RoPE",
        "triton_poi_fused_cat_cos_mul_sin_stack_0": "RoPE",
        "triton_red_fused__to_copy_mean_pow_rsqrt_1": "norms and modulation",
        "multi_tensor_apply_kernel<FusedAdamW>": "optimizer",
        "elementwise_kernel": "other",
    }
    got = {name: bench_train_step.kernel_category(name) for name in expected}
    assert got == expected, {n: (got[n], expected[n]) for n in expected if got[n] != expected[n]}


def test_speed_up_is_against_the_compiled_reference():
    rows = [{"name": "triton", "ms": 1.0}, {"name": "torch.compile(reference)", "ms": 2.0},
            {"name": "eager reference", "ms": 8.0}]
    assert baseline_of(rows)["name"] == "torch.compile(reference)"
    assert baseline_of(rows[:1] + rows[2:])["name"] == "eager reference"  # else the slowest
    assert baseline_of([{"name": "x", "error": "E"}]) is None


def test_step_flops_of_the_2b_like_stack():
    """Written out for the 2B-like stack: blocks 0-2 temporal and block 3 joint, cross-view
    (joint) layers at blocks 1 and 3, REPA's two relation terms."""
    st = bench_train_step.STACKS[0]
    N, C, L, D = st.tokens, 2048, 1200, 128
    temporal = 4 * (2 * 3) * 16 * (4 * L) ** 2 * D            # groups: batch x views
    joint = 4 * (2 * 4) * 16 * (3 * L) ** 2 * D               # groups: batch x frames
    linear = (2 * N * (64 * C + C * 64)                         # patch embedding, final layer
              + 6 * 2 * N * 4 * C * C + 4 * 2 * N * 2 * C * 4 * C
              + 2 * N * (27 * C * C + C * 1024)
              + 2 * 8 * 3600 * 256 * 2 * 1024 + 2 * 2 * 14400 * 1024 * 2 * 1024)
    expected = 3 * linear + 3.5 * (3 * temporal + 3 * joint)
    assert abs(bench_train_step.step_flops(st) - expected) <= 1e-9 * expected


def test_quick_training_step_case_runs():
    cases = bench_train_step.cases(torch.device("cpu"), quick=True)
    assert [c.peer for c in cases] == list(bench_train_step.CPU_MODES)
    rows = run_cases(cases, torch.device("cpu"), {"matmul_tflops": 1.0, "copy_gbps": 1.0},
                     log=lambda _: None)
    for row in rows:
        assert "error" not in row, row
        assert row["ms"] > 0 and row["tokens_per_s"] > 0 and "tokens/s" in row["extra"]
    meta = {"device_name": "cpu", "torch": "", "triton": "", "commit": "", "date": ""}
    table = format_markdown(rows, {"copy_gbps": 1, "copy_bytes": 1, "copy_ms": 1,
                                   "matmul_dtype": "float32", "matmul_n": 1,
                                   "matmul_tflops": 1.0}, meta)
    assert "vs PyTorch eager" in table and "tokens/s" in table


def test_rounds_keep_each_cases_fastest_round():
    """With rounds, every case is timed once per round, in order, and keeps its fastest
    round's fields (the other rounds' times listed); a case failing in a later round is
    recorded as failed, and the others go on."""
    order = []

    def timings(name, times):
        it = iter(times)

        def measure():
            order.append(name)
            ms = next(it)
            if ms is None:
                raise RuntimeError(f"{name} broke")
            return {"ms": ms, "extra": f"{name} at {ms}"}
        return Case("op", "fwd", "S1", "float32", name, fn=None, flops=1e9, measure=measure)

    cases = [timings("a", [3.0, 1.0, 2.0]), timings("b", [1.5, None, 9.0])]
    rows = run_cases(cases, torch.device("cpu"), {"matmul_tflops": 1.0, "copy_gbps": 1.0},
                     log=lambda _: None, rounds=3)
    assert order == ["a", "b", "a", "b", "a"], order
    a, b = rows
    assert a["ms"] == 1.0 and a["tflops"] == 1.0 and a["ms_rounds"] == [3.0, 1.0, 2.0], a
    assert a["extra"] == "a at 1.0; rounds 3.000 / 1.000 / 2.000 ms", a
    assert b["error"] == "RuntimeError: b broke" and b["ms_rounds"] == [1.5], b


def _run_file(path, device, rows):
    path.write_text(json.dumps({"meta": {"device_name": device, "commit": "c"},
                                "rows": [{"group": g, "name": n, "ms": ms} for g, n, ms in rows]}))
    return str(path)


def test_compare_takes_each_rows_fastest_round(tmp_path, capsys):
    """Rounds of each side: a row's fastest counts, so one disturbed round does not flag it;
    a row slower in every round does."""
    def run(name, fwd, bwd):
        return _run_file(tmp_path / name, "GPU", [("op fwd", "triton", fwd),
                                                  ("op bwd", "triton", bwd)])

    b1, b2 = run("b1.json", 1.0, 2.0), run("b2.json", 1.2, 2.1)
    a1, a2 = run("a1.json", 1.3, 2.3), run("a2.json", 1.01, 2.2)
    assert compare.main(["diff", f"{b1},{b2}", f"{a1},{a2}"]) == 1
    out = capsys.readouterr().out
    lines = {line.split()[1]: line for line in out.splitlines() if line.startswith("op ")}
    assert "1.010" in lines["fwd"] and "SLOWER" not in lines["fwd"], out
    assert "1.100 SLOWER" in lines["bwd"], out
    assert "1 of the paired rows slower" in out and "fastest of 2 / 2 rounds" in out, out
    assert compare.main(["diff", b2, a2]) == 0  # one round each: 2.2 / 2.1 passes


def test_compare_refuses_runs_from_different_devices(tmp_path, capsys):
    b1 = _run_file(tmp_path / "b1.json", "GPU A", [("op fwd", "triton", 1.0)])
    b2 = _run_file(tmp_path / "b2.json", "GPU B", [("op fwd", "triton", 1.0)])
    a1 = _run_file(tmp_path / "a1.json", "GPU A", [("op fwd", "triton", 1.0)])
    assert compare.main(["diff", f"{b1},{b2}", a1]) == 2
    assert compare.main(["diff", b1, _run_file(tmp_path / "a2.json", "GPU B", [])]) == 2
    assert "refused" in capsys.readouterr().out


def test_masked_attention_peers_agree():
    """The masked-attention group's peers compute the same masked attention (the full one
    aside), so its speed-ups compare like with like."""
    device = torch.device("cpu")
    for name, group, size, causal in (("views", bench_attention_masks._NEIGHBOURS, 32, False),
                                      ("causal", torch.ones(3, 3, dtype=torch.bool).tril(), 32,
                                       True)):
        peers = bench_attention_masks._peers(device, 3 * size, size, group, causal)
        q = torch.randn(2, 3 * size, 4, 16)
        k, v = torch.randn(2, 3 * size, 2, 16), torch.randn(2, 3 * size, 2, 16)
        want = peers["sdpa dense bool mask"](q, k, v)
        got = peers["paiworld auto (masked)"](q, k, v)
        assert torch.allclose(got, want, atol=1e-5), (name, (got - want).abs().max())
        assert not torch.allclose(peers["paiworld auto (full, for scale)"](q, k, v), want)



def test_qk_norm_rope_peers_agree():
    """The fused op, paiworld unfused and the user's form (``F.rms_norm`` + the reference
    rotation) compute the same thing, for both rotations, so the group compares like with
    like."""
    device = torch.device("cpu")
    B, S, H, D = 1, 6, 2, 16
    q, k = torch.randn(B, S, H, D), torch.randn(B, S, H, D)
    wq, wk = 1 + 0.1 * torch.randn(D), 1 + 0.1 * torch.randn(D)
    for name, rotation in bench_qk_norm_rope._rotations(B, S, D, device).items():
        want = bench_qk_norm_rope._user(q, k, wq, wk, rotation)
        for peer in (bench_qk_norm_rope._fused("triton"), bench_qk_norm_rope._fused("cpp"),
                     bench_qk_norm_rope._unfused):
            got = peer(q, k, wq, wk, rotation)
            for a, b in zip(got, want):
                assert torch.allclose(a, b, atol=1e-5), (name, (a - b).abs().max())


@pytest.mark.slow
def test_qk_norm_rope_tile_sweep_runs_on_the_interpreter(capsys):
    """The fused RMSNorm + RoPE tile sweep at its smoke size: every candidate's backward gives
    the first one's dq (the table's difference column reads 0 or rounding)."""
    from benchmarks import tune_qk_norm_rope

    tune_qk_norm_rope.main(["--smoke"])
    table = capsys.readouterr().out.split("=== qk_norm_rope tile sweep ===")[1]
    rows = [line for line in table.splitlines() if line.startswith("bwd")]
    assert len(rows) == len(tune_qk_norm_rope.CANDIDATES)
    assert all(float(line.rsplit(" ", 1)[1]) < 1e-4 for line in rows), table


def test_gluon_backward_tune_rows_in_turn_keep_their_fastest_round(monkeypatch):
    """The backward tune tool times its rows in turn once per round and keeps each row's
    fastest; ``--only`` keeps the rows naming one of its texts, ``--skip`` drops them."""
    from benchmarks import tune_attention_gluon_backward as tune

    order, times = [], {"a": iter([3.0, 1.0, 2.0]), "b": iter([1.5, 4.0, 9.0])}

    def fake_time_ms(fn, device):
        order.append(fn())
        return next(times[order[-1]])
    monkeypatch.setattr(tune, "time_ms", fake_time_ms)
    rows = {"a": (lambda: "a", ""), "b": (lambda: "b", "")}
    got = tune._fastest_rounds(rows, torch.device("cpu"), rounds=3)
    assert order == ["a", "b"] * 3, order
    assert got == {"a": 1.0, "b": 1.5}, got
    assert tune._kept("ws dq split", only=("split",), skip=())
    assert not tune._kept("ws dq split", only=("Geo-RoPE",), skip=())
    assert not tune._kept("ws dq split", only=(), skip=("dq",))
    assert tune._kept("ws", only=(), skip=())


def test_gluon_backward_tune_skips_tiles_that_do_not_fit(capsys):
    """The tune tool leaves out (and says so) a row whose tiles do not fit sm_90, with the
    Geo-RoPE angles counted for the Geo-RoPE rows where the kernel holds them: at D 128 the
    split dQ reduction does not fit with 3 dK/dV slots, and fits with Geo-RoPE (a pass turns dk
    back: no angles); the dQ kernel with 4 slots fits without the angles only."""
    from benchmarks import tune_attention_gluon_backward as tune
    from paiworld.kernels.attention_gluon.backward_tiles import gluon_backward_tiles

    q = torch.empty(8, 3600, 40, 128, dtype=torch.bfloat16)
    split = gluon_backward_tiles(128, q.dtype, 3600)
    assert tune._fits(split, q, True, "ws + Geo-RoPE, epilogue")
    assert capsys.readouterr().out == ""
    assert not tune._fits(dataclasses.replace(split, dkdv_stages=3), q, False, "ws 3 stages")
    assert capsys.readouterr().out == "B8 S3600 H40 D128 ws 3 stages: tiles do not fit, skipped\n"
    deep = dataclasses.replace(gluon_backward_tiles(128, q.dtype, 3600, reducible=False),
                               dq_stages=4)
    assert tune._fits(deep, q, False, "ws dq kernel 4 stages")
    assert capsys.readouterr().out == ""
    assert not tune._fits(deep, q, True, "ws dq kernel 4 stages + Geo-RoPE")
    assert capsys.readouterr().out == (
        "B8 S3600 H40 D128 ws dq kernel 4 stages + Geo-RoPE: tiles do not fit, skipped\n")


def test_gluon_backward_tune_geo_rope_rows(monkeypatch):
    """The tune tool's Geo-RoPE rows: the default tiles turning dq and dk back, the dQ
    kernel's, the single partition's and the pass after the plain backward; "dk by a pass"
    (the default with ``dk_epilogue=False``) at D 64 only, where the default's dK/dV kernel
    holds the angles (at D 128 it is the default)."""
    from benchmarks import tune_attention_gluon_backward as tune

    def backwards(q, k, v, dout, out, lse, scale):
        return (lambda tiles=None: ("epilogue", tiles)), (lambda tiles=None: ("pass", tiles))
    monkeypatch.setattr(tune, "geo_rope_backwards", backwards)
    monkeypatch.setattr(tune, "_versus", lambda got, want, against: got)
    for D in (64, 128):
        q = torch.empty(16, 3072, 16, D, dtype=torch.bfloat16)
        rows = tune._geo_rope_rows(q, q, q, q, q, None, D ** -0.5, keep=lambda name: True)
        named = {"ws + Geo-RoPE, epilogue", "ws dq kernel + Geo-RoPE, epilogue",
                 "ws, then Geo-RoPE kernel",
                 *(f"pipelined{name} + Geo-RoPE, epilogue" for name in tune.PIPELINED_VARIANTS)}
        if D == 64:
            named.add("ws + Geo-RoPE, dk by a pass")
        assert set(rows) == named, (D, sorted(rows))
        assert rows["ws + Geo-RoPE, epilogue"][1] == ("epilogue", None), D
        if D == 64:
            _, (_, tiles) = rows["ws + Geo-RoPE, dk by a pass"]
            assert not tiles.dk_epilogue and tiles.dq_split, tiles


def test_gluon_backward_tune_small_programs_fit_with_the_angles():
    """The tune tool's single-partition variants at 64 rows per program are one warpgroup per
    kernel and fit sm_90 at both head dims with Geo-RoPE's angles (their Geo-RoPE rows run)."""
    from benchmarks import tune_attention_gluon_backward as tune
    from paiworld.kernels.attention_gluon.backward_tiles import gluon_backward_tiles

    for D in (64, 128):
        q = torch.empty(8, 3600, 2, D, dtype=torch.bfloat16)
        base = gluon_backward_tiles(D, q.dtype, 3600, "pipelined")
        for name, fields in tune.PIPELINED_VARIANTS.items():
            tiles = dataclasses.replace(base, **fields)
            assert tiles.dkdv_warps == tiles.dq_warps == 4, (D, name, tiles)
            assert tune._fits(tiles, q, True, "pipelined" + name), (D, name)
