"""`chorus demo`: the main job (``chorus.demo``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import tyro

from chorus.demo import DemoSettings


@dataclass(frozen=True)
class Demo:
    """The main job: scripted basket_lift demonstrations -> LoRA finetune of the pretrained tiny base ->
    policy server -> decentralized rollouts through the client package -> results table, video, report."""

    settings: Annotated[DemoSettings, tyro.conf.arg(name="")]  # --episodes ...; --eval.episodes ... for the evaluation

    def run(self) -> None:
        from chorus.demo import run_demo

        run_demo(self.settings)
