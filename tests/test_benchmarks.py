"""The benchmark harness (smoke mode, with or without torch), the PyTorch twin (with torch)
and the XLA CPU flag set-up."""

import json
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import cases, gpu_train, timing
from sgl_jax import model, runtime
from sgl_jax.config import ModelConfig

try:
    import torch

    from benchmarks import torch_twin
except ImportError:  # the twin is optional (extra "bench"); the harness must run without it
    torch = torch_twin = None

needs_torch = pytest.mark.skipif(torch is None, reason="torch not installed (extra 'bench')")


def _shapes_param_count(config: ModelConfig) -> int:
    dummy = jnp.zeros((1, 16, 16, 3))
    shapes = jax.eval_shape(model.SGLNet(config).init, jax.random.key(0), dummy)
    return sum(int(np.prod(leaf.shape)) for leaf in jax.tree.leaves(shapes))


@needs_torch
@pytest.mark.parametrize(
    "config",
    [
        ModelConfig(),
        cases.model_config("cpu", smoke=False),
        ModelConfig(width=0.1, spatial_layers=6, context_3x3=0),
    ],
    ids=["paper", "cpu-preset", "narrow-s6-no3x3"],
)
def test_twin_has_the_flax_parameter_count(config):
    assert torch_twin.param_count(torch_twin.build(config)) == _shapes_param_count(config)


@needs_torch
def test_twin_rejects_transformer_spatial_block():
    with pytest.raises(ValueError, match="spatial_block='conv'"):
        torch_twin.build(ModelConfig(spatial_block="transformer"))


@needs_torch
def test_twin_rejects_a_separate_head_width():
    with pytest.raises(ValueError, match="head_width"):
        torch_twin.build(ModelConfig(width=0.25, head_width=0.5))


@needs_torch
def test_twin_rejects_pixel_points():
    with pytest.raises(ValueError, match="pixel_points"):
        torch_twin.build(ModelConfig(width=0.25, pixel_points=True))


@needs_torch
def test_twin_rejects_feature_dropout():
    with pytest.raises(ValueError, match="feature_dropout"):
        torch_twin.build(ModelConfig(width=0.25, feature_dropout=0.1))


@needs_torch
@pytest.mark.parametrize("size,context_3x3", [((16, 24), 6), ((40, 32), 6), ((40, 32), 3)])
def test_twin_computes_what_the_flax_model_computes(size, context_3x3):
    config = ModelConfig(width=0.125, spatial_layers=2, context_3x3=context_3x3)
    params = cases.random_params(config, seed=1)
    images = np.random.default_rng(0).integers(0, 256, (2, *size, 3), dtype=np.uint8)
    coords, conf = jax.jit(model.apply)(params, jnp.asarray(images))
    net = torch_twin.load_flax_variables(torch_twin.build(config).eval(), params.variables)
    x = cases._torch_inputs(torch, images, config)
    with torch.no_grad():
        t_coords, t_conf = net(x)
    np.testing.assert_allclose(t_coords.permute(0, 2, 3, 1).numpy(), coords, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(t_conf.permute(0, 2, 3, 1).numpy(), conf, rtol=1e-4, atol=1e-5)
    assert coords.shape == (2, size[0] // 8, size[1] // 8, 3)


@needs_torch
def test_twin_does_the_work_of_the_preset_net():
    # The speed ratios compare the two frameworks on the presets' own net: the twin's conv
    # FLOPs must be what XLA counts for the Flax forward (plus its few elementwise ops).
    config = cases.model_config("cpu", smoke=False)
    params = cases.random_params(config)
    images = jnp.zeros((1, 32, 48, 3), jnp.uint8)
    flops = jax.jit(model.apply).lower(params, images).compile().cost_analysis()["flops"]
    convs = _conv_flops(config, 32, 48)
    assert convs <= flops <= 1.2 * convs


def _in_bounds_taps(size: int, kernel: int, stride: int, pad: int) -> int:
    """Kernel taps that land inside the input, summed over the output positions of one axis."""
    outputs = (size + 2 * pad - kernel) // stride + 1
    return sum(sum(0 <= o * stride - pad + t < size for t in range(kernel)) for o in range(outputs))


def _conv_flops(config: ModelConfig, height: int, width: int) -> float:
    """2 x the multiply-adds of every convolution of the twin over in-bounds taps (XLA's cost
    analysis does not count the zero padding), from hooks on its layers."""
    total = []

    def hook(module, inputs, output):
        _, _, h, w = inputs[0].shape
        (k, _), (s, _), (p, _) = module.kernel_size, module.stride, module.padding
        taps = _in_bounds_taps(h, k, s, p) * _in_bounds_taps(w, k, s, p)
        total.append(2.0 * taps * module.in_channels * module.out_channels)

    net = torch_twin.build(config)
    for layer in net.modules():
        if isinstance(layer, torch.nn.Conv2d):
            layer.register_forward_hook(hook)
    with torch.no_grad():
        net(torch.zeros(1, 3, height, width).contiguous(memory_format=torch.channels_last))
    return sum(total)


@pytest.mark.slow
def test_smoke_run_writes_the_documented_json(tmp_path):
    out = tmp_path / "bench.json"
    from benchmarks import run

    # The backend of this test process is already up, so the XLA flags cannot apply anyway.
    argv = ["--smoke", "--no-xla-config", "--json", str(out), "--cases", "forward/*", "train/*"]
    report = run.main(argv + ["pnp*", "train_stage2*"])
    assert json.loads(out.read_text()) == json.loads(json.dumps(report))
    cpu = report["meta"]["cpu"]  # which CPU kind the figures come from
    assert cpu["model"] and set(cpu["key_flags"]) <= set(cpu["flags"])
    by_name = {c["name"]: c for c in report["cases"]}
    assert {"forward/cpu/32x48/b1", "train_twin/cpu/32x48/b2"} <= set(by_name)
    stage2 = by_name["train_stage2/cpu/32x48/b2/n3"]
    assert stage2["torch_ms"] is None
    assert stage2["items_per_s"] == pytest.approx(2 * 3 * 1e3 / stage2["jax_ms"])
    for case in report["cases"]:
        for key in ("jax_ms", "torch_ms", "speedup_vs_torch", "flops", "gflops_per_s"):
            assert key in case
        assert case["jax_ms"] > 0
        if case["torch_ms"] is not None:
            assert case["speedup_vs_torch"] == pytest.approx(case["torch_ms"] / case["jax_ms"])
    forward = by_name["forward/cpu/32x48/b1"]
    if torch is not None:
        convs = _conv_flops(cases.model_config("cpu", smoke=True), 32, 48)
        # XLA counts the convolutions plus a few elementwise ops (bias, ReLU, normalisation).
        assert convs <= forward["flops"] <= 1.2 * convs
    else:
        assert forward["torch_ms"] is None and forward["speedup_vs_torch"] is None
    assert forward["fraction_of_matmul_peak"] == pytest.approx(
        forward["gflops_per_s"] / forward["matmul_peak_gflops"]
    )
    assert all(s["reason"] for s in report["skipped"])


@pytest.mark.slow
def test_conv_layer_benchmark_smoke_run(tmp_path):
    from benchmarks import conv_layers

    out = tmp_path / "convs.json"
    for flags, passes in (([], "forward+backward"), (["--forward"], "forward")):
        rows = conv_layers.main(["--smoke", "--json", str(out), *flags])
        assert json.loads(out.read_text()) == rows and len(rows) == 2
        for row in rows:
            assert row["lax_ms"] > 0 and row["sgl_jax_ms"] > 0 and row["pass"] == passes
            assert ("torch_ms" in row) == (torch is not None)


def test_crop_shape_benchmark_smoke_run(tmp_path):
    from benchmarks import crop_shapes

    out = tmp_path / "crops.json"
    assert (
        crop_shapes.main(["--smoke", "--shapes", "2x16x24", "--repeats", "2", "--json", str(out)])
        == 0
    )
    report = json.loads(out.read_text())
    reference, crop = report["rows"]
    assert reference["shape"] == "4x24x32" and crop["shape"] == "2x16x24"
    assert reference["pixel_throughput_vs_whole_frames"] == 1.0
    assert crop["pixels_per_step"] == 2 * 16 * 24 and crop["ms_median"] > 0
    expected = (crop["pixels_per_step"] / crop["ms_median"]) / (
        4 * 24 * 32 / reference["ms_median"]
    )
    assert crop["pixel_throughput_vs_whole_frames"] == pytest.approx(expected)
    assert report["meta"]["cpu"]["model"]
    with pytest.raises(ValueError, match="multiples of 8"):
        crop_shapes.parse_shape("16x50x64")
    with pytest.raises(ValueError, match="BxHxW"):
        crop_shapes.parse_shape("16x48")


def test_merge_xla_flags_keeps_the_users_setting():
    merged = runtime.merge_xla_flags(
        "--xla_cpu_use_thunk_runtime=false --xla_cpu_experimental_ynn_fusion_type=dot",
        ["--xla_cpu_experimental_ynn_fusion_type=", "--xla_cpu_enable_fast_math=false"],
    )
    assert merged.split() == [
        "--xla_cpu_use_thunk_runtime=false",
        "--xla_cpu_experimental_ynn_fusion_type=dot",
        "--xla_cpu_enable_fast_math=false",
    ]


def test_configure_xla_leaves_accelerator_runs_alone(monkeypatch):
    monkeypatch.setenv("JAX_PLATFORMS", "cuda,cpu")
    monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/tmp/x")
    assert runtime.configure_xla_for_cpu(["--xla_cpu_enable_fast_math=false"]) == (
        "--xla_dump_to=/tmp/x"
    )


def test_configure_xla_warns_once_the_backend_is_up(monkeypatch):
    jax.devices()  # the backend of this test process is initialised
    monkeypatch.delenv("JAX_PLATFORMS", raising=False)
    monkeypatch.delenv("JAX_PLATFORM_NAME", raising=False)
    monkeypatch.setenv("XLA_FLAGS", "")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert runtime.configure_xla_for_cpu(["--xla_cpu_enable_fast_math=false"]) == ""
    assert any("after JAX initialised" in str(w.message) for w in caught)


_CPUINFO = """processor\t: 0
vendor_id\t: GenuineIntel
model name\t: Intel(R) Xeon(R) Platinum 8480+
flags\t\t: fpu sse2 avx2 fma avx512f avx512bw amx_tile avx512_bf16 amx_bf16

processor\t: 1
vendor_id\t: GenuineIntel
model name\t: Intel(R) Xeon(R) Platinum 8480+
flags\t\t: fpu sse2 avx2 fma avx512f avx512bw amx_tile avx512_bf16 amx_bf16
"""


def test_cpu_info_reads_model_and_flags():
    info = timing.cpu_info(_CPUINFO)
    assert info["model"] == "Intel(R) Xeon(R) Platinum 8480+"
    assert info["vendor"] == "GenuineIntel"
    assert info["key_flags"] == ["avx2", "fma", "avx512f", "avx512bw", "avx512_bf16"] + [
        "amx_tile",
        "amx_bf16",
    ]
    assert info["flags"] == sorted(_CPUINFO.split("flags\t\t: ")[1].split("\n")[0].split())
    amd = timing.cpu_info("vendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC\nflags\t: avx2 fma\n")
    assert amd["key_flags"] == ["avx2", "fma"] and amd["model"] == "AMD EPYC"
    assert timing.cpu_info()["model"]  # this machine: /proc/cpuinfo or platform


def test_bundle_prep_case_on_real_frames(shared_7scenes, monkeypatch):
    # Smoke size: the first frames of the redkitchen sample, k = 2, one build.
    monkeypatch.setattr(cases, "shared_7scenes", lambda: shared_7scenes)
    ctx = cases.Context(smoke=True, repeats=1, peak_gflops=None, use_torch=False)
    (row,) = cases.run_bundle_prep(ctx)
    assert (
        row["name"] == f"bundle_prep/7scenes-redkitchen-sample/{cases.BUNDLE_SMOKE_FRAMES}frames/k2"
    )
    assert row["pairs"] >= cases.BUNDLE_SMOKE_FRAMES - 1
    assert row["items_per_s"] == pytest.approx(row["pairs"] * 1e3 / row["jax_ms"])
    assert row["matches_per_pair_median"] >= 100 and row["pairs_without_matches"] == 0
    assert 0 < row["patch_matches_per_pair_median"] <= row["matches_per_pair_median"]
    # Consecutive real frames under ground-truth poses: verified matches sit on their
    # epipolar lines to about a pixel (7-Scenes poses and depth are not exact).
    assert row["raw_epipolar_px_median"] < 1.5 and row["raw_epipolar_over_4px_pct"] < 3.0
    assert row["patch_transfer_px_median"] < row["raw_transfer_px_median"]


def test_bundle_phases_on_the_dev_scene(shared_7scenes, monkeypatch, tmp_path):
    # The per-phase profile on the first frames of the dev scene: both phases timed, the
    # module's patching undone, the JSON written; a missing scene stops it loudly.
    from benchmarks import bundle_phases
    from sgl_jax import bundles

    if not (shared_7scenes / cases.BUNDLE_SCENE).is_dir():
        pytest.skip(f"{cases.BUNDLE_SCENE} not found at {shared_7scenes}")
    monkeypatch.setattr(bundle_phases, "shared_7scenes", lambda: shared_7scenes)
    scan, match = bundles.scan_frames, bundles.compute_matches
    out = tmp_path / "phases.json"
    result = bundle_phases.main(["5", "--json", str(out)])
    assert bundles.scan_frames is scan and bundles.compute_matches is match
    assert result["N"] == 5 and result["pairs"] >= 4 and set(result["phases"]) == {"scan", "match"}
    assert result["ub_pairs_per_s"] == pytest.approx(2e3 / result["cpu_ms_per_pair"])
    assert result["matches_med"] >= 100 and 0 < result["patch_med"] <= result["matches_med"]
    assert json.loads(out.read_text())["result"]["pairs"] == result["pairs"]
    monkeypatch.setattr(bundle_phases, "shared_7scenes", lambda: tmp_path)
    with pytest.raises(SystemExit, match="not found"):
        bundle_phases.main(["5"])


def test_gpu_train_summary_from_metrics(tmp_path):
    rows = [
        {"event": "train", "step": 10, "wall_s": 5.0, "loss": 2.0, "steps_per_second": 2.0},
        {"step": 20, "time": 1010.0, "loss": 1.0, "steps_per_second": 2.5},  # old row: no event
        {"event": "eval", "step": 10, "wall_s": 6.0, "test_median_cm": 30.0, "test_median_deg": 9},
        {"event": "eval", "step": 20, "time": 1012.0, "train_s": 11.0, "test_median_cm": 8.0}
        | {"test_median_deg": 3},
    ]
    path = tmp_path / "metrics.jsonl"
    path.write_text("\n".join(json.dumps(r) for r in rows) + "\n\n")
    train_rows, eval_rows = gpu_train.read_metrics(path)
    assert [r["step"] for r in train_rows] == [10, 20] and len(eval_rows) == 2
    summary = gpu_train.summarise(train_rows, eval_rows, start_time=1000.0)
    assert summary["steps_done"] == 20 and summary["steps_per_second"] == 2.5
    first = {"step": 20, "wall_s": 12.0, "train_s": 11.0}
    assert summary["first_reached"] == {"10cm_5deg": first, "5cm_2deg": None}
    assert [e["wall_s"] for e in summary["evaluations"]] == [6.0, 12.0]
    assert gpu_train.read_metrics(tmp_path / "missing.jsonl") == ([], [])


@pytest.mark.slow
def test_gpu_train_runs_on_cpu(tmp_path):
    # The GPU script's training half with tiny settings on CPU, so that it cannot rot.
    out = tmp_path / "gpu.json"
    out.write_text(json.dumps({"cases": []}))
    argv = ["--json", str(out), "--workdir", str(tmp_path / "w"), "--scene-preset", "small"]
    argv += ["--train-frames", "3", "--test-frames", "2", "--preset", "cpu", "--steps", "2"]
    argv += ["--eval-every", "1", "--eval-frames", "2", "--budget-s", "500"]
    argv += ["--set", "train.batch_size=2", "--set", "train.log_every=1"]
    assert gpu_train.main(argv) == 0
    report = json.loads(out.read_text())
    assert report["cases"] == []  # merged, not overwritten
    run = report["stage1_run"]
    assert run["render"]["returncode"] == 0 and run["train"]["returncode"] == 0, run
    assert run["steps_done"] == 2 and not run["train"]["timed_out"]
    _, eval_rows = gpu_train.read_metrics(tmp_path / "w" / "run" / "metrics.jsonl")
    assert len(run["evaluations"]) == len(eval_rows) == 2  # eval_every 1, 2 steps
    assert gpu_train.main(["--json", str(out), "--steps", "0"]) == 2


def test_time_to_accuracy_first_hit_best_and_stage_filter(tmp_path):
    from benchmarks import time_to_accuracy

    run = tmp_path / "runs" / "job"
    run.mkdir(parents=True)
    evals = [(1, 100, 30.0, 9.0), (1, 200, None, None), (1, 300, 9.0, 4.0), (1, 400, 8.0, 4.5)]
    evals += [(2, 410, 4.0, 1.5)]
    rows = [
        {"event": "eval", "stage": s, "step": n, "train_s": n / 10, "wall_s": n / 9}
        | {"test_median_cm": cm, "test_median_deg": deg}
        for s, n, cm, deg in evals
    ]
    rows.append({"event": "train", "stage": 1, "step": 400, "steps_per_second": 5.0})
    (run / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    (run / "config.json").write_text(json.dumps({"train": {"stage1_steps": 400}}))
    records = tmp_path / "records"
    records.mkdir()
    (records / "job.json").write_text(json.dumps({"commit": "abc", "cpu": {"model": "x"}}))
    out = tmp_path / "out.json"
    argv = [str(run), "--stage", "1", "--records", str(records), "--json", str(out)]
    assert time_to_accuracy.main(argv) == 0
    (row,) = json.loads(out.read_text())["runs"]
    hit = row["first_reached"]["10cm_5deg"]
    assert (hit["step"], hit["train_s"]) == (300, 30.0)  # the null (failed) median is skipped
    assert row["first_reached"]["5cm_2deg"] is None  # only reached in stage 2
    assert row["best"]["step"] == 400 and row["steps_per_second"] == {"1": 5.0}
    assert row["config"]["stage1_steps"] == 400 and row["record"]["commit"] == "abc"
    all_stages = time_to_accuracy.describe(run / "metrics.jsonl", None, None)
    assert all_stages["first_reached"]["5cm_2deg"]["step"] == 410
    assert time_to_accuracy.main([str(tmp_path / "nothing")]) == 2


def test_loop_timers_wrap_and_restore():
    from benchmarks import loop
    from sgl_jax import sharding
    from sgl_jax import train as train_lib
    from sgl_jax.data import pipeline

    originals = (train_lib.train_step_stage1, sharding.shard_batch, pipeline.make_batch)
    next_fn = pipeline.BatchIterator.__next__
    timers = loop.LoopTimers()
    with timers.patch():
        assert train_lib.train_step_stage1 is not originals[0]
        assert pipeline.BatchIterator.__next__ is not next_fn
        timers.add("batch_wait", 0.5)
        step = timers.timed("x", lambda: None, stage=2, first="first_x")
        step(), step(), step()
    assert (train_lib.train_step_stage1, sharding.shard_batch, pipeline.make_batch) == originals
    assert pipeline.BatchIterator.__next__ is next_fn
    assert timers.per_step_ms(1, 10) == {"batch_wait": 50.0}
    assert dict(timers.calls[2]) == {"first_x": 1, "x": 2}  # the first (compiling) call apart
    assert set(timers.per_step_ms(2, 2)) == {"first_x", "x"}
    config = loop.loop_config(True, 6, 2)
    train = config.train
    assert (train.stage1_steps, train.stage2_steps, train.eval_every) == (6, 2, 0)
    assert train.log_every == 3
    assert config.data.image_height == 32


def test_gpu_train_summary_skips_evaluations_where_every_frame_failed():
    # An evaluation whose frames all failed PnP logs null medians; it reaches no target.
    rows = [
        {
            "event": "eval",
            "step": 1,
            "wall_s": 1.0,
            "test_median_cm": None,
            "test_median_deg": None,
        },
        {"event": "eval", "step": 2, "wall_s": 2.0, "test_median_cm": 4.0, "test_median_deg": 1.5},
    ]
    reached = gpu_train.summarise([], rows, 0.0)["first_reached"]
    assert {hit["step"] for hit in reached.values()} == {2}


def test_conv_ab_times_the_forward_without_the_rewrites():
    ctx = cases.Context(smoke=True, repeats=1, peak_gflops=None, use_torch=False, conv_ab=True)
    rows = cases.run_forward(ctx, cases.Shape("cpu", 32, 48, 1))
    assert [row["name"] for row in rows] == [
        "forward/cpu/32x48/b1",
        "forward_xla_convs/cpu/32x48/b1",
    ]
    ab = rows[1]
    assert ab["rewrites_speedup"] == pytest.approx(ab["jax_ms"] / rows[0]["jax_ms"])
    # The A/B's forward is the other program: XLA's image-layer conv, not the tap sum.
    assert rows[0]["flops"] != ab["flops"]
