"""Training: presets and overrides, the loop, checkpoints that serve alone and resume bit for bit,
data-parallel runs in two processes, and one-line errors for bad input."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from chorus.cli import main
from chorus.commands.train import parse
from chorus.data.synthetic import write_synthetic_team
from chorus.errors import ChorusError
from chorus.training import checkpoints as ck
from chorus.training.config import OptimConfig, TrainConfig
from chorus.training.data import Slice, StepBatchSampler
from chorus.training.presets import get_preset, list_presets, register_preset
from chorus.training.schedule import warmup_cosine
from chorus.training.trainer import train, train_to_completion
from tests.helpers import debug, run


def trained_state(run: Path, step: int) -> dict[str, torch.Tensor]:
    """Everything that must agree between two runs: weights, optimizer moments, EMA."""
    d = run / "checkpoints" / str(step)
    out = {f"opt.{k}": v for k, v in load_file(d / "training_state/optimizer.safetensors").items()}
    if (d / "model").is_dir():
        out |= {f"w.{k}": v for k, v in load_file(d / "model/model.safetensors").items()}
    else:
        out |= {f"w.{k}": v for k, v in load_file(d / "training_state/trainable.safetensors").items()}
    if (d / "ema.safetensors").is_file():
        out |= {f"ema.{k}": v for k, v in load_file(d / "ema.safetensors").items()}
    return out


# ------------------------------------------------------------------------------------ presets and CLI
def test_paper_presets_carry_the_appendix_table() -> None:
    presets = list_presets()
    for task in ("basket_lift", "handover", "tape_measure", "three_robot_transport"):
        assert task in presets and f"pi05_{task}" in presets
        c = get_preset(f"pi05_{task}")
        o = c.optim
        assert (c.model, c.finetune, c.batch_size, c.num_steps) == ("pi05", "lora", 64, 20_000)
        assert (o.peak_lr, o.decay_lr, o.warmup_steps, o.decay_steps) == (2.5e-5, 2.5e-6, 1000, 30_000)
        assert (o.b1, o.b2, o.weight_decay, o.clip_grad_norm) == (0.9, 0.95, 1e-10, 1.0)
        assert (c.lora.vlm_rank, c.lora.expert_rank) == (16, 32)
        assert c.data.weighting == "uniform"
        # §3.2: the three-robot team upweights the Kinova 2x; two-robot teams sample uniformly
        assert c.data.robot_weights == ({"kinova": 2.0} if task == "three_robot_transport" else {})
        assert get_preset(task).data.robot_weights == c.data.robot_weights
    from chorus.models.config import get_model_config

    assert get_model_config("pi05").action_horizon == 50  # the paper's training chunk size


def test_schedule_matches_the_paper_shape() -> None:
    lr = warmup_cosine(peak=2.5e-5, warmup=1000, decay_steps=30_000, floor=2.5e-6)
    assert lr(0) == pytest.approx(2.5e-5 / 1001)
    assert lr(1000) == pytest.approx(2.5e-5)
    assert lr(15_500) == pytest.approx((2.5e-5 + 2.5e-6) / 2)  # cosine half-way
    assert lr(20_000) > lr(30_000) == pytest.approx(2.5e-6)
    assert all(lr(s) >= lr(s + 500) for s in range(1000, 30_000, 500))


def test_overrides_by_dotted_name_and_typos() -> None:
    c = parse(["basket_lift", "--exp-name", "a", "--optim.peak-lr", "3e-4", "--data.robot-weights", "kinova", "2"])
    assert c.optim.peak_lr == 3e-4 and c.data.robot_weights == {"kinova": 2.0} and c.name == "basket_lift"
    assert get_preset("basket_lift").optim.peak_lr != 3e-4  # presets are frozen, overrides make copies
    with pytest.raises(ChorusError, match="did you mean 'pretrain_tiny'"):
        parse(["pretrain_tiyn", "--exp-name", "a"])


def _plugin(tmp_path: Path, monkeypatch, name: str, source: str) -> None:
    """Write the module ``name`` and name it in CHORUS_PLUGINS."""
    (tmp_path / f"{name}.py").write_text(source)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("CHORUS_PLUGINS", name)


def test_user_presets_register_from_a_plugin_module(tmp_path: Path, monkeypatch, capsys) -> None:
    _plugin(
        tmp_path,
        monkeypatch,
        "my_presets",
        "from chorus.training import register_preset, get_preset\n"
        "register_preset('my_team', get_preset('debug').replace(num_steps=1), 'mine')\n",
    )
    code, out, _ = run(capsys, "train", "--list")
    assert code == 0 and "my_team" in out
    with pytest.raises(ChorusError, match="already registered"):
        register_preset("my_team", TrainConfig())
    code, out, err = run(capsys, "train", "my_team", "--exp-name", "x", "--runs-dir", tmp_path / "runs")
    assert code == 0, err
    assert ck.list_checkpoints(tmp_path / "runs" / "my_team" / "x")[-1].name == "1"


def test_plugins_hold_for_every_command_not_only_train(tmp_path: Path, monkeypatch, capsys) -> None:
    _plugin(
        tmp_path,
        monkeypatch,
        "my_models",
        "from chorus.models.config import build_config, register_model_config\n"
        "register_model_config('pi05_tiny_from_a_plugin', build_config('tiny_vlm', 'tiny_expert', 'tiny/8'))\n",
    )
    code, out, err = run(capsys, "model", "configs")
    assert code == 0, err
    assert "pi05_tiny_from_a_plugin" in out
    monkeypatch.setenv("CHORUS_PLUGINS", "no_such_plugin_module")
    code, _, err = run(capsys, "model", "configs")
    assert code == 2 and "CHORUS_PLUGINS names 'no_such_plugin_module'" in err and err.count("\n") == 1


# ---------------------------------------------------------------------------------------- the loop
def test_debug_trains_two_steps_from_the_command_line(tmp_path: Path, capsys) -> None:
    code, _, err = run(
        capsys, "train", "debug", "--exp-name", "smoke", "--runs-dir", tmp_path / "runs", "--num-steps", "2"
    )
    assert code == 0, err
    r = tmp_path / "runs" / "debug" / "smoke"
    ckpt = ck.resolve_checkpoint(r)
    assert ckpt.name == "2"
    for f in ("train_config.json", "model/model.safetensors", "norm_stats.json", "robots.json", "git.json"):
        assert (ckpt / f).is_file(), f
    rows = [json.loads(x) for x in (r / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in rows if "train/loss" in x] == [1, 2]
    assert {"val/kinova", "val/yam"} <= {k for x in rows for k in x}  # per-robot validation loss
    assert (r / "loss_curve.png").stat().st_size > 1000 and any((r / "tensorboard").iterdir())
    # The same directory again is refused; --overwrite replaces it.
    code, _, err = run(capsys, "train", "debug", "--exp-name", "smoke", "--runs-dir", tmp_path / "runs")
    assert code == 2 and "--overwrite" in err and "Traceback" not in err


def test_loss_falls_when_training_longer(tmp_path: Path) -> None:
    optim = OptimConfig(peak_lr=2e-3, warmup_steps=5, decay_steps=60, decay_lr=2e-4)
    cfg = debug(tmp_path, num_steps=60, val_every=0, save_every=60, batch_size=8, optim=optim)
    res = train(cfg, show_progress=False)
    rows = [json.loads(x) for x in (res.run / "metrics.jsonl").read_text().splitlines()]
    losses = [x["train/loss"] for x in rows]
    assert np.mean(losses[-10:]) < 0.75 * np.mean(losses[:5])  # ~1.44 -> ~0.88 measured


def test_checkpoint_alone_serves(tmp_path: Path) -> None:
    res = train(debug(tmp_path, num_steps=2, ema_decay=0.9), show_progress=False)
    moved = tmp_path / "elsewhere"
    shutil.copytree(res.checkpoint, moved)
    shutil.rmtree(res.run)  # nothing of the run but the copied checkpoint remains
    exported = tmp_path / "exported"
    assert main(["train", "export", str(moved), str(exported)]) == 0
    assert not (exported / "training_state").exists() and (exported / "COMPLETE").is_file()
    model, ckpt = ck.load_policy_model(exported)
    meta, stats = ck.read_meta(ckpt)
    assert [r.name for r in meta.robots] == ["kinova", "yam"] and set(stats) == {"kinova", "yam"}
    ema = load_file(moved / "ema.safetensors")
    k = next(iter(ema))
    assert torch.equal(dict(model.named_parameters())[k], ema[k])  # serving prefers the EMA weights
    from chorus.models.inputs import ModelInputs
    from chorus.models.pi05.model import Observation

    obs = Observation.fake(model.config, batch_size=2, slots=meta.slots)
    a = model.sample_actions(obs, noise=torch.zeros(2, model.config.action_horizon, 32))
    assert a.shape == (2, model.config.action_horizon, 32) and torch.isfinite(a).all()
    assert ModelInputs(model.config).config == model.config


def test_the_normalisation_floor_travels_with_the_checkpoint(tmp_path: Path) -> None:
    from chorus.policy import Policy
    from chorus.transforms import MIN_SCALE, Normalizer

    data = dataclasses.replace(get_preset("debug").data, min_spread=0.05)
    ckpt = train(debug(tmp_path, num_steps=1, data=data), show_progress=False).checkpoint
    meta, stats = ck.read_meta(ckpt)
    assert meta.min_spread == 0.05
    policy = Policy.load(ckpt)
    for name, pipe in policy.pipelines.items():
        want = Normalizer.from_stats(stats[name].action, meta.norm_mode, 0.05).scale
        assert np.array_equal(pipe.action_norm.scale, want)
    name = next(iter(policy.pipelines))
    default = Normalizer.from_stats(stats[name].action, meta.norm_mode).scale
    assert not np.array_equal(policy.pipelines[name].action_norm.scale, default)  # the floor changed something
    # A checkpoint written before the floor was recorded was trained with the default.
    robots = json.loads((ckpt / ck.ROBOTS_FILE).read_text())
    del robots["min_spread"]
    (ckpt / ck.ROBOTS_FILE).write_text(json.dumps(robots))
    assert ck.read_meta(ckpt)[0].min_spread == MIN_SCALE


@pytest.mark.parametrize("finetune", ["full", "lora"])
def test_resume_is_bit_exact(tmp_path: Path, finetune: str) -> None:
    kw = {"finetune": finetune, "ema_decay": 0.8, "save_every": 2, "val_every": 2}
    kw["data"] = get_preset("debug").data.__class__(**{**get_preset("debug").data.__dict__, "augment_shift": 2})
    straight = train(debug(tmp_path, "straight", num_steps=4, **kw), show_progress=False)
    train(debug(tmp_path, "resumed", num_steps=2, **kw), show_progress=False)
    resumed = train(debug(tmp_path, "resumed", num_steps=4, resume=True, **kw), show_progress=False)
    a, b = trained_state(straight.run, 4), trained_state(resumed.run, 4)
    assert a.keys() == b.keys() and len(a) > 10
    diff = [k for k in a if not torch.equal(a[k], b[k])]
    assert not diff, diff[:3]
    assert trained_state(straight.run, 2).keys() == a.keys()
    assert not all(torch.equal(trained_state(straight.run, 2)[k], a[k]) for k in a)  # steps 3-4 did change them


def test_train_to_completion_continues_a_stopped_run_and_skips_a_finished_one(tmp_path: Path) -> None:
    kw = {"save_every": 2, "keep_checkpoints": 0}
    straight = train(debug(tmp_path, "straight", num_steps=4, **kw), show_progress=False)
    cfg = debug(tmp_path, "stopped", num_steps=4, **kw)
    run = train_to_completion(cfg, show_progress=False)
    shutil.rmtree(run / "checkpoints" / "4")  # stopped between the saves of steps 2 and 4
    (run / "checkpoints" / "2" / "kept").touch()
    assert train_to_completion(cfg, show_progress=False) == run
    assert (run / "checkpoints" / "2" / "kept").is_file()  # continued from step 2, not started over
    a, b = trained_state(straight.run, 4), trained_state(run, 4)
    assert not [k for k in a if not torch.equal(a[k], b[k])]
    (run / "checkpoints" / "4" / "kept").touch()
    assert train_to_completion(cfg, show_progress=False) == run  # finished: nothing retrained
    assert (run / "checkpoints" / "4" / "kept").is_file()
    train_to_completion(cfg.replace(seed=cfg.seed + 1), show_progress=False)  # another configuration: anew
    assert not (run / "checkpoints" / "2" / "kept").exists() and (run / "checkpoints" / "4").is_dir()


def lora_on_synthetic_team(tmp_path: Path, name: str, **changes):
    """A 2-step pretrained debug base and a LoRA finetune config on a small synthetic team -> (base, config)."""
    base = train(debug(tmp_path, "base", num_steps=2), show_progress=False)
    team = write_synthetic_team(tmp_path / "team2", episodes=3, seconds=1.5, image_size=32, seed=5)
    assert run_stats(team) == 0
    cfg = debug(tmp_path, name, finetune="lora", init=str(base.run), **changes)
    return base, cfg.replace(
        data=cfg.data.__class__(path=str(team), image_hw=(32, 32), num_workers=0, val_fraction=0.34)
    )


def test_a_seed_names_one_model_whatever_the_process_ran_before(tmp_path: Path) -> None:
    # The LoRA matrices are initialised from torch's global generator; a harness trains one cell after
    # another in one process, so a run must seed it itself, or its model depends on what ran before.
    _, cfg = lora_on_synthetic_team(tmp_path, "a", num_steps=2, save_every=2)
    states = []
    for name, seed, disturb in (("a", 0, 1), ("b", 0, 2), ("c", 1, 1)):
        torch.manual_seed(disturb)  # what other work left the global generator at
        torch.rand(disturb * 7)
        run = train(cfg.replace(exp_name=name, seed=seed), show_progress=False).run
        states.append(trained_state(run, 2))
    a, b, c = states
    assert a.keys() == b.keys() and len(a) > 10
    assert not [k for k in a if not torch.equal(a[k], b[k])]  # same seed: the same model, bit for bit
    assert [k for k in a if not torch.equal(a[k], c[k])]  # another seed: another model


def test_lora_finetune_from_a_pretrained_checkpoint_keeps_the_base_frozen(tmp_path: Path) -> None:
    base, cfg = lora_on_synthetic_team(tmp_path, "ft", num_steps=3, save_every=3)
    res = train(cfg, show_progress=False)
    ckpt = res.checkpoint
    base_w = load_file(base.checkpoint / "model/model.safetensors")
    saved_base = load_file(ckpt / "base/model.safetensors")
    assert base_w.keys() == saved_base.keys() and all(torch.equal(base_w[k], saved_base[k]) for k in base_w)
    assert (ckpt / "adapter/adapter_model.safetensors").is_file()
    assert (ckpt / "base/model.safetensors").stat().st_nlink >= 2  # hard-linked to the run's base copy
    merged, _ = ck.load_policy_model(ckpt)
    # Adapters moved the weights away from the base...
    w = dict(merged.named_parameters())
    assert not torch.equal(w["expert.layers.0.mlp.down_proj.weight"], base_w["expert.layers.0.mlp.down_proj.weight"])
    # ... and weights without adapters (norms, embeddings) stayed exactly the base's.
    assert torch.equal(w["vlm.embed_tokens.weight"], base_w["vlm.embed_tokens.weight"])


def run_stats(team: Path) -> int:
    return main(["data", "stats", str(team)])


# ------------------------------------------------------------------------------------ the data stream
def test_world_of_two_sees_the_batch_of_one_accumulating_two(toy_team: Path) -> None:
    from chorus.data.sampler import RobotSampler
    from chorus.data.team import TeamDataset
    from chorus.data.tuples import TeamTupleDataset, TupleConfig, compute_team_stats

    team = TeamDataset(toy_team)
    ds = TeamTupleDataset(team, compute_team_stats(team), TupleConfig(horizon=4, image_hw=(16, 16)))

    def stream(world: int, accum: int) -> list[list[int]]:
        out = []
        for rank in range(world):
            sl = Slice(rank, world, accum, 8 // (world * accum))
            s = StepBatchSampler(RobotSampler(ds, seed=3), sl, batch_size=8, start=1, num_steps=3)
            out.append(list(s))
        return out

    (single,) = stream(1, 2)
    r0, r1 = stream(2, 1)
    assert [single[0], single[1]] == [r0[0], r1[0]] and [single[2], single[3]] == [r0[1], r1[1]]
    assert stream(1, 1)[0][0] == single[0] + single[1]  # the whole step-1 batch in one micro-batch


def test_two_process_ddp_matches_one_process_accumulating(tmp_path: Path) -> None:
    """torchrun, two gloo processes with 2 tuples each == one process accumulating two micro-batches of 2,
    for DDP (with and without activation checkpointing) and for FSDP with a resume in between."""
    common = ["--runs-dir", str(tmp_path / "runs"), "--num-steps", "3", "--batch-size", "4", "--save-every", "3"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    ddp = subprocess.run(
        [*torchrun, "-m", "chorus.cli", "train", "debug", "--exp-name", "ddp", *common],
        check=False,
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert ddp.returncode == 0, ddp.stderr[-3000:]
    assert main(["train", "debug", "--exp-name", "acc", "--grad-accum", "2", *common]) == 0
    a = trained_state(tmp_path / "runs/debug/ddp", 3)
    b = trained_state(tmp_path / "runs/debug/acc", 3)
    assert a.keys() == b.keys()
    worst = max(float((a[k] - b[k]).abs().max()) for k in a)
    assert worst < 1e-5, worst
    rows = (tmp_path / "runs/debug/ddp/metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["step"] for x in rows if "train/loss" in x] == [1, 2, 3]  # rank 0 alone logs
    # Activation checkpointing under DDP (find_unused_parameters: the VLM's last layers reach no loss)
    # trains the same weights as the plain accumulating run.
    ckpt = subprocess.run(
        [
            *torchrun,
            "-m",
            "chorus.cli",
            "train",
            "debug",
            "--exp-name",
            "ddp-ckpt",
            "--activation-checkpointing",
            *common,
        ],
        check=False,
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert ckpt.returncode == 0, ckpt.stderr[-3000:]
    d = trained_state(tmp_path / "runs/debug/ddp-ckpt", 3)
    assert max(float((d[k] - b[k]).abs().max()) for k in d) < 1e-5
    # Sharded (FSDP2) full finetuning, interrupted after 2 steps and resumed: the same weights again.
    fsdp = [*torchrun, "-m", "chorus.cli", "train", "debug", "--exp-name", "fsdp", "--strategy", "fsdp", *common]
    first = subprocess.run([*fsdp, "--num-steps", "2"], check=False, capture_output=True, text=True, env=env)
    assert first.returncode == 0, first.stderr[-3000:]
    second = subprocess.run([*fsdp, "--resume"], check=False, capture_output=True, text=True, env=env)
    assert second.returncode == 0, second.stderr[-3000:]
    c = {k: v for k, v in trained_state(tmp_path / "runs/debug/fsdp", 3).items() if k.startswith("w.")}
    assert c.keys() == {k for k in b if k.startswith("w.")}  # (optimizer state is keyed by name there)
    assert max(float((c[k] - b[k]).abs().max()) for k in c) < 1e-5


# ------------------------------------------------------------------------------------------ bad input
def test_bad_input_is_one_line(tmp_path: Path, capsys, toy_team: Path) -> None:
    runs = tmp_path / "runs"
    (toy_team / "norm_stats.json").unlink(missing_ok=True)
    code, _, err = run(capsys, "train", "basket_lift", "--exp-name", "a", "--runs-dir", runs, "--init", "None",
                       "--data.path", toy_team)  # fmt: skip
    assert code == 2 and "chorus data stats" in err and "Traceback" not in err
    assert run_stats(toy_team) == 0
    capsys.readouterr()
    code, _, err = run(capsys, "train", "debug", "--exp-name", "b", "--runs-dir", runs, "--data.no-synthetic",
                       "--data.path", toy_team, "--data.robot-weights", "ur5", "2")  # fmt: skip
    assert code == 2 and "unknown robot(s) ['ur5']" in err
    code, _, err = run(capsys, "train", "debug", "--exp-name", "c", "--runs-dir", runs, "--data.no-synthetic",
                       "--data.path", tmp_path / "nothing")  # fmt: skip
    assert code == 2 and "not found" in err
    code, _, err = run(capsys, "train", "basket_lift", "--exp-name", "d", "--runs-dir", runs,
                       "--data.path", toy_team, "--init", tmp_path / "no_base")  # fmt: skip
    assert code == 2 and "pretrain_tiny" in err
    code, _, err = run(capsys, "train", "debug", "--exp-name", "e", "--runs-dir", runs, "--batch-size", "5",
                       "--grad-accum", "2")  # fmt: skip
    assert code == 2 and "does not split" in err
    code, _, err = run(capsys, "train", "debug", "--runs-dir", runs)
    assert code == 2 and "--exp-name" in err


def test_an_unreadable_stream_fails_before_step_one_and_an_unwritable_runs_dir_is_one_line(
    tmp_path: Path, capsys, toy_team: Path, monkeypatch
) -> None:
    assert run_stats(toy_team) == 0
    capsys.readouterr()
    (toy_team / "robots/yam/videos/observation.images.wrist/chunk-000/file-001.mp4").write_bytes(b"")
    code, _, err = run(capsys, "train", "debug", "--exp-name", "v", "--runs-dir", tmp_path / "runs",
                       "--data.no-synthetic", "--data.path", toy_team, "--num-steps", "1")  # fmt: skip
    assert code == 2 and "Traceback" not in err
    assert "observation.images.wrist/chunk-000/file-001.mp4" in err and "cannot be opened" in err
    assert not (tmp_path / "runs/debug/v/metrics.jsonl").exists()  # no step ran
    # A runs directory the user may not write to: the OS's refusal, as one line.
    real_mkdir = Path.mkdir

    def refuse(self: Path, *args, **kwargs):
        if "locked" in self.parts:
            raise PermissionError(13, "Permission denied", str(self))
        return real_mkdir(self, *args, **kwargs)

    monkeypatch.setattr(Path, "mkdir", refuse)
    code, _, err = run(capsys, "train", "debug", "--exp-name", "w", "--runs-dir", tmp_path / "locked")
    assert code == 2 and "Traceback" not in err
    assert err.strip() == f"error: {tmp_path / 'locked/debug/w'}: Permission denied"


def test_corrupt_checkpoint_on_resume_is_one_line(tmp_path: Path, capsys) -> None:
    res = train(debug(tmp_path, "x", num_steps=2), show_progress=False)
    opt = res.checkpoint / "training_state" / "optimizer.safetensors"
    opt.write_bytes(opt.read_bytes()[:100])
    args = ["train", "debug", "--exp-name", "x", "--runs-dir", tmp_path / "runs", "--num-steps", "4", "--resume"]
    code, _, err = run(capsys, *args)
    assert code == 2 and "optimizer.safetensors" in err and "corrupt" in err and "Traceback" not in err
    (res.checkpoint / "COMPLETE").unlink()  # an interrupted save is not a checkpoint
    code, _, err = run(capsys, *args)
    assert code == 2 and "nothing to resume" in err


def test_a_shortened_finetune_trains_the_model_its_base_was_built_with(tmp_path: Path) -> None:
    """The harness and the demo finetune a base as it is: a stem base gets the stem's config, the committed
    base the preset's, a base not yet trained the preset's (the trainer then says it is missing), and
    weights no config describes a one-line error."""
    from chorus.models import Pi05Model, get_model_config
    from chorus.models.weights import save_pretrained
    from chorus.training.presets import TINY_BASE, shortened_finetune

    def finetune(init: Path | str):
        return shortened_finetune("basket_lift", data="d", runs_dir=tmp_path, exp_name="x", steps=10, init=init)

    save_pretrained(Pi05Model(get_model_config("pi05_tiny_stem")), tmp_path / "stem")
    assert finetune(tmp_path / "stem").model == "pi05_tiny_stem"
    assert finetune(TINY_BASE).model == "pi05_tiny"
    assert finetune(tmp_path / "nothing").model == "pi05_tiny"
    odd = get_model_config("pi05_tiny_stem")
    odd = dataclasses.replace(odd, vision=dataclasses.replace(odd.vision, stem=(8, 16, 96)))
    save_pretrained(Pi05Model(odd), tmp_path / "odd")
    with pytest.raises(ChorusError, match=r"stem \[8, 16, 96\]\) matches no registered model config"):
        finetune(tmp_path / "odd")
