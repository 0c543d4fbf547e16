"""``chorus serve CHECKPOINT``: the policy server (see :mod:`chorus.serving.server`)."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path

import tyro

from chorus.console import console


@dataclass(frozen=True)
class Serve:
    """Serve a trained checkpoint over websockets (openpi's wire format), batching robots' queries."""

    checkpoint: tyro.conf.Positional[Path]  # a checkpoint or run directory (CHORUS or diffusion baseline)
    host: str = "127.0.0.1"  # bind address; localhost unless you mean to expose it
    port: int = 8000
    robot: str | None = None  # serve only this robot (one server per robot)
    api_key: str | None = None  # require "Authorization: Api-Key <key>" on connect
    max_batch: int = 8  # queries per forward pass at most
    window_ms: float = 5.0  # how long the first query of a batch waits for others
    device: str = "cpu"
    #: multiply the sampler's starting noise by this (1: π0.5's sampling; 0: deterministic chunks, which
    #: scored best on basket_lift, docs/serving.md)
    noise_scale: float = 1.0

    def run(self) -> None:
        import logging

        from chorus.runtime.evaluate import load_served_policy
        from chorus.serving.server import PolicyServer

        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
        policy = load_served_policy(self.checkpoint, device=self.device, noise_scale=self.noise_scale)
        server = PolicyServer(policy, host=self.host, port=self.port, robot=self.robot, api_key=self.api_key,
                              max_batch=self.max_batch, window_ms=self.window_ms)  # fmt: skip
        robots = ", ".join(server.metadata["robots"])
        console.print(f"serving {self.checkpoint} ({robots}) on ws://{self.host}:{self.port} (GET /healthz)")
        with contextlib.suppress(KeyboardInterrupt):
            server.serve_forever()
