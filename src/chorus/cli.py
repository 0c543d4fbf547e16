"""The `chorus` command line: `chorus <group> <command> [args]` (tyro).

Groups and commands:
  data info | validate | stats | team-create | synth | tour   team datasets
  embodiments list | show                               registered robots
  model configs | inspect | random | repatch | restem   the π0.5 backbone and its checkpoints
  sim tasks | collect | play | perturb | collect-pretrain | cues   simulated teams (MuJoCo)
  train PRESET --exp-name NAME [overrides] | train --list    training runs (presets: `chorus train --list`)
  serve CHECKPOINT [--host 127.0.0.1] [--port 8000] [--robot NAME]   the policy server
  rollout CHECKPOINT TASK [--episodes 30] [--network-ms R MS] [--video out.mp4]   rollouts in simulation
  experiment q1|q2|q3|q4|async|table1|all|prune  the paper's questions on the fixed protocol, with reports
  eval grasps CKPT TASK [--trace] | probe CKPT TASK ROBOT   what a trained policy does and depends on
  demo                                                  the main job, end to end
"""

from __future__ import annotations

import sys
from typing import Annotated

import tyro

from chorus.commands.data import Data, Embodiments
from chorus.commands.demo import Demo
from chorus.commands.eval import Eval
from chorus.commands.experiment import ExperimentCommand
from chorus.commands.model import Model
from chorus.commands.rollout import Rollout
from chorus.commands.serve import Serve
from chorus.commands.sim import Sim
from chorus.console import err_console
from chorus.errors import ChorusError

Command = (
    Annotated[Data, tyro.conf.subcommand("data")]
    | Annotated[Embodiments, tyro.conf.subcommand("embodiments")]
    | Annotated[Model, tyro.conf.subcommand("model")]
    | Annotated[Sim, tyro.conf.subcommand("sim")]
    | Annotated[Serve, tyro.conf.subcommand("serve")]
    | Annotated[Rollout, tyro.conf.subcommand("rollout")]
    | Annotated[ExperimentCommand, tyro.conf.subcommand("experiment")]
    | Annotated[Eval, tyro.conf.subcommand("eval")]
    | Annotated[Demo, tyro.conf.subcommand("demo")]
)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    try:
        from chorus.training.presets import load_plugins

        load_plugins()  # CHORUS_PLUGINS' presets, model configs and prompt hooks hold for every command
        if args[:1] == ["train"]:  # presets are a runtime registry, so this group parses on its own
            from chorus.commands.train import main as train_main

            train_main(args[1:])
            return 0
        cmd = tyro.cli(
            Command, args=args, prog="chorus", description=__doc__, config=(tyro.conf.OmitSubcommandPrefixes,)
        )
        cmd.run()
    except ChorusError as e:
        err_console.print(f"error: {e}", markup=False, highlight=False, soft_wrap=True)
        return 2
    except OSError as e:
        if e.filename is None:  # not about a file the user named or owns: a bug, keep its traceback
            raise
        where = e.filename if e.filename2 is None else f"{e.filename} -> {e.filename2}"
        err_console.print(f"error: {where}: {e.strerror or e}", markup=False, highlight=False, soft_wrap=True)
        return 2
    except KeyboardInterrupt:
        err_console.print("interrupted")
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
