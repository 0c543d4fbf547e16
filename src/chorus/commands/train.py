"""``chorus train PRESET --exp-name NAME [--dotted.overrides ...]``, ``chorus train --list`` and
``chorus train export CHECKPOINT OUT`` (a checkpoint without its training state, to share or deploy).

Every field of :class:`~chorus.training.config.TrainConfig` can be overridden by its dotted name, e.g.
``chorus train basket_lift --exp-name lr3e4 --optim.peak-lr 3e-4 --data.path outputs/data/basket_lift``.
Under ``torchrun`` every process runs this same command.
"""

from __future__ import annotations

import tyro

from chorus.console import console, err_console
from chorus.console import table as _table
from chorus.errors import ChorusError
from chorus.training.config import TrainConfig
from chorus.training.presets import get_preset, list_presets

USAGE = (
    "usage: chorus train PRESET --exp-name NAME [--overwrite | --resume] [--field.sub-field VALUE ...]"
    " | chorus train --list | chorus train export CHECKPOINT OUT"
)


def print_presets() -> None:
    t = _table(
        "training presets (chorus train PRESET --exp-name NAME)",
        "preset",
        "model",
        "init",
        "data",
        "steps",
        "batch",
        "about",
    )
    for name, (cfg, about) in list_presets().items():
        data = "generated toy team" if cfg.data.synthetic else cfg.data.path
        t.add_row(name, cfg.model, cfg.init or "random", data, str(cfg.num_steps), str(cfg.batch_size), about)
    console.print(t)


def parse(argv: list[str]) -> TrainConfig:
    """The preset named first, with the rest of the command line as overrides."""
    if not argv or argv[0] in ("-h", "--help"):
        if argv:
            console.print(USAGE)
            print_presets()
            raise SystemExit(0)
        raise ChorusError(f"name a preset; {USAGE} (`chorus train --list` shows them)")
    name, rest = argv[0], argv[1:]
    if name.startswith("-"):
        raise ChorusError(f"name a preset first; {USAGE}")
    base = get_preset(name)
    return tyro.cli(TrainConfig, default=base, args=rest, prog=f"chorus train {name}", description=__doc__)


def export(argv: list[str]) -> None:
    if len(argv) != 2 or any(a.startswith("-") for a in argv):
        raise ChorusError("usage: chorus train export CHECKPOINT_OR_RUN OUT")
    from chorus.training.checkpoints import export_checkpoint, resolve_checkpoint

    out = export_checkpoint(argv[0], argv[1])
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    console.print(f"ok: {resolve_checkpoint(argv[0])} -> {out} ({size / 2**20:.1f} MiB, no training state)")


def main(argv: list[str]) -> None:
    if argv[:1] == ["--list"]:
        print_presets()
        return
    if argv[:1] == ["export"]:
        export(argv[1:])
        return
    config = parse(argv)
    from chorus.training.trainer import train

    try:
        train(config)
    except ChorusError:
        raise
    except RuntimeError as e:
        if "out of memory" in str(e).lower():
            raise ChorusError(f"out of memory ({e}); lower --batch-size or raise --grad-accum") from None
        raise
    err_console.print(f"run directory: {config.runs_dir}/{config.name}/{config.exp_name}")
