"""The memory plan against measured allocations, what it says of full-size π0.5, the fitting of a
micro-batch to a card, `chorus model memory`, and the GPU benchmark script's CPU smoke run."""

from __future__ import annotations

import gc
import itertools
import json
import sys
from pathlib import Path

import pytest
import torch

from chorus.cli import main
from chorus.errors import ChorusError
from chorus.models import ModelBatch, Observation, Pi05Model, get_model_config
from chorus.models.lora import apply_lora, trainable_counts
from chorus.models.memory import GB, MemorySettings, fit, measure_peak, parse_bytes, plan_memory


def _batch(cfg, b: int) -> ModelBatch:
    obs = Observation.fake(cfg, batch_size=b, slots=("top", "wrist"))
    h = cfg.action_horizon
    return ModelBatch(
        obs, torch.randn(b, h, 32), torch.ones(b, 32, dtype=torch.bool), torch.zeros(b, h, dtype=torch.bool)
    )


def _model(cfg, finetune: str, checkpointing: bool):
    torch.manual_seed(0)
    model = Pi05Model(cfg)
    if finetune == "lora":
        model = apply_lora(model)
    (model.get_base_model() if finetune == "lora" else model).activation_checkpointing = checkpointing
    return model


def _measure(model, batch, *, draws: int, bf16: bool, forward_only: bool = False) -> float:
    def step() -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            loss = model(batch, noise_draws=draws).mean()
            if not forward_only:
                loss.backward()
            step.loss = loss  # kept alive past the measurement: what forward left for backward

    step()  # warm-up
    model.zero_grad(set_to_none=True)
    step.loss = None
    peak = measure_peak(step)
    if forward_only:
        from torch.profiler import ProfilerActivity, profile

        step.loss = None
        gc.collect()
        with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
            step()
        events = [e.nbytes() for e in prof.profiler.kineto_results.events() if e.name() == "[memory]"]
        peak = float(sum(events))  # allocated at the end of forward
    model.zero_grad(set_to_none=True)
    return peak


GRID = [
    *(("pi05_dummy", ft, ck, k, 8) for ft, ck, k in itertools.product(("full", "lora"), (False, True), (1, 4))),
    *(("pi05_tiny", ft, ck, 1, b) for ft, ck, b in itertools.product(("full", "lora"), (False, True), (3, 16))),
]


@pytest.mark.parametrize(("name", "finetune", "checkpointing", "draws", "b"), GRID)
def test_the_plan_is_within_15_percent_of_the_measured_peak_on_cpu(name, finetune, checkpointing, draws, b) -> None:
    """fp32 (a CPU's training precision): the step's peak above the resident weights, measured from the
    profiler's allocation events; and under bf16 autocast, what forward keeps for backward."""
    cfg = get_model_config(name)
    model, batch = _model(cfg, finetune, checkpointing), _batch(cfg, b)
    settings = MemorySettings(
        batch=b, finetune=finetune, precision="fp32", checkpointing=checkpointing, noise_draws=draws
    )
    measured = _measure(model, batch, draws=draws, bf16=False)
    planned = plan_memory(cfg, settings).peak_backward
    assert abs(planned / measured - 1) < 0.15, (planned / 2**20, measured / 2**20)
    bf16 = MemorySettings(**{**settings.__dict__, "precision": "bf16"})
    kept = _measure(model, batch, draws=draws, bf16=True, forward_only=True)
    plan = plan_memory(cfg, bf16)
    assert abs((plan.activations + plan.weight_cache) / kept - 1) < 0.15, (plan.activations / 2**20, kept / 2**20)


def test_the_plan_counts_parameters_as_the_model_and_peft_do() -> None:
    cfg = get_model_config("pi05_tiny")
    model = apply_lora(Pi05Model(cfg))
    counts = trainable_counts(model)
    plan = plan_memory(cfg, MemorySettings(finetune="lora"))
    assert plan.params == sum(p.numel() for p in model.parameters())
    trained = counts["lora_vlm"] + counts["lora_expert"] + counts["full_trained"]
    assert plan.trainable == sum(p.numel() for p in model.parameters() if p.requires_grad) == trained
    full = plan_memory(cfg, MemorySettings(finetune="full"))
    assert full.trainable == full.params == sum(p.numel() for p in Pi05Model(cfg).parameters())
    assert full.grads == 4 * full.params and full.optimizer == 8 * full.params


def test_what_the_plan_says_of_full_size_pi05() -> None:
    """The goals of the issue, as the plan states them for the paper's recipe (effective batch 64)."""
    cfg = get_model_config("pi05")
    lora = MemorySettings(finetune="lora", precision="bf16", checkpointing=True)
    fitted = fit(cfg, lora, effective_batch=64, budget=24 * GB)
    assert fitted is not None and fitted[0] * fitted[1] == 64 and fitted[2].peak <= 0.9 * 24 * GB
    full = MemorySettings(finetune="full", precision="bf16", checkpointing=True)
    fitted_full = fit(cfg, full, effective_batch=64, budget=80 * GB)
    assert fitted_full is not None and fitted_full[2].peak <= 0.9 * 80 * GB
    # Without checkpointing neither does (not even one tuple of LoRA on 24 GB at this budget's headroom).
    assert fit(cfg, MemorySettings(finetune="full", precision="bf16"), effective_batch=64, budget=48 * GB) is None
    plain, ck = (
        plan_memory(cfg, lora.__class__(batch=16)),
        plan_memory(cfg, MemorySettings(batch=16, checkpointing=True)),
    )
    assert ck.activations < 0.1 * plain.activations


def test_fit_takes_the_largest_micro_batch_that_divides_the_batch_and_fits() -> None:
    cfg = get_model_config("pi05_dummy")
    s = MemorySettings(finetune="full", precision="fp32")
    peaks = {m: plan_memory(cfg, MemorySettings(**{**s.__dict__, "batch": m})).peak for m in (1, 2, 3, 4, 6, 12)}
    budget = (peaks[4] + peaks[6]) / 2 / 0.9  # 4 fits (less 10 % headroom), 6 does not
    micro, accum, plan = fit(cfg, s, effective_batch=12, budget=budget)
    assert (micro, accum) == (4, 3) and plan.peak == peaks[4]
    micro, accum, _ = fit(cfg, s, effective_batch=12, budget=budget, world_size=2)
    assert (micro, accum) == (3, 2)  # 6 per process: 6 does not fit, 3 does
    assert fit(cfg, s, effective_batch=12, budget=peaks[1] * 0.5) is None
    with pytest.raises(ChorusError, match="does not split"):
        fit(cfg, s, effective_batch=12, budget=budget, world_size=5)


def test_parse_bytes() -> None:
    assert parse_bytes("24GB") == parse_bytes("24 GiB") == parse_bytes("24g") == 24 * GB
    assert parse_bytes("512MB") == 512 * 2**20 and parse_bytes("1.5TB") == 1.5 * 2**40
    for bad in ("", "lots", "24 parsecs", "-3GB"):
        with pytest.raises(ChorusError, match="not an amount of memory"):
            parse_bytes(bad)


def test_chorus_model_memory_prints_the_plan_and_what_fits(capsys) -> None:
    code = main(["model", "memory", "pi05", "--batch", "64", "--checkpointing", "--budget", "24GB"])
    out = capsys.readouterr().out
    assert code == 0
    assert "optimizer state" in out and "joint 0..16" in out and "vision 0..26" in out
    assert "fits 24GB" in out and "= batch 64" in out
    code = main(["model", "memory", "pi05", "--batch", "64", "--finetune", "full", "--budget", "24GB"])
    assert code == 0 and "does not fit 24GB" in capsys.readouterr().out
    assert main(["model", "memory", "pi05", "--budget", "lots"]) == 2
    assert "not an amount of memory" in capsys.readouterr().err


def test_training_fits_its_micro_batch_to_the_given_memory(tmp_path: Path, capsys) -> None:
    """`--gpu-memory`: the effective batch stays, the accumulation is what the plan fits."""
    from chorus.training.presets import get_preset

    cfg = get_model_config("pi05_dummy")
    s = MemorySettings(finetune="full", precision="fp32", cameras=2)
    p2, p4 = (plan_memory(cfg, MemorySettings(**{**s.__dict__, "batch": m})).peak for m in (2, 4))
    budget_mb = (p2 + p4) / 2 / 0.9 / 2**20
    assert get_preset("debug").batch_size == 4
    code = main(["train", "debug", "--exp-name", "fit", "--runs-dir", str(tmp_path / "runs"), "--num-steps", "2",
                 "--gpu-memory", f"{budget_mb:.3f}MB"])  # fmt: skip
    out = capsys.readouterr().out
    assert code == 0, out
    assert "memory plan: 2 tuple(s) per forward x 2 accumulation step(s)" in out
    assert "batch 4 = 2 per process x 1 process(es) x 2" in out
    saved = json.loads((tmp_path / "runs/debug/fit/checkpoints/2/train_config.json").read_text())
    assert saved["grad_accum"] == 1 and saved["gpu_memory"].endswith("MB")  # the record keeps what was asked
    code = main(["train", "debug", "--exp-name", "auto", "--runs-dir", str(tmp_path / "runs"), "--num-steps", "1",
                 "--gpu-memory", "auto"])  # fmt: skip
    assert code == 0 and "no CUDA device, grad_accum 1 as given" in capsys.readouterr().out
    code = main(["train", "debug", "--exp-name", "tiny", "--runs-dir", str(tmp_path / "runs"), "--gpu-memory", "1MB"])
    assert code == 2 and "does not fit" in capsys.readouterr().err


def test_the_gpu_benchmark_runs_small_on_a_cpu(tmp_path: Path) -> None:
    sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
    try:
        import gpu_pi05
    finally:
        sys.path.pop(0)
    args = gpu_pi05.Args(config="pi05_dummy", device="cpu", micro_batches=(2,), sample_batches=(1, 2), repeats=1,
                         out=tmp_path / "gpu.json")  # fmt: skip
    result = gpu_pi05.main(args)
    rows = {r["what"]: r for r in result["rows"]}
    steps = {f"{ft} step, micro 2{ck}" for ft in ("lora", "full") for ck in ("", ", checkpointed")}
    assert set(rows) == steps | {"sample, 1 robots batched", "sample, 2 robots batched"}
    for r in rows.values():
        assert isinstance(r["ms"], float) and r["ms"] > 0
    for r in (r for r in rows.values() if "micro" in r["what"]):
        assert 0.5 < r["measured_over_plan"] < 2.0 and r["tokens_per_s"] > 0
    assert json.loads((tmp_path / "gpu.json").read_text())["benchmark"] == "gpu_pi05"
