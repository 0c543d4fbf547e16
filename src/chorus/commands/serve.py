"""``chorus serve CHECKPOINT``: the policy server (see :mod:`chorus.serving.server`)."""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from pathlib import Path

import tyro

from chorus.console import console, err_console
from chorus.errors import ChorusError
from chorus.models.pi05.guidance import MAX_GUIDANCE
from chorus.policy import DEFAULT_NOISE_SCALE, check_max_guidance

API_KEY_ENV = "CHORUS_API_KEY"


def resolve_api_key(flag: str | None, file: Path | None, env: str | None) -> str | None:
    """The server's API key from ``--api-key``, ``--api-key-file`` or $CHORUS_API_KEY (one of them), or None."""
    if flag is not None and file is not None:
        raise ChorusError("give the API key once: --api-key or --api-key-file, not both")
    if file is not None:
        try:
            lines = file.read_text().splitlines()
        except OSError as e:
            raise ChorusError(f"{file}: cannot read the API key file ({e.strerror or e})") from None
        except UnicodeDecodeError:
            raise ChorusError(f"{file}: the API key file is not text") from None
        key = lines[0].strip() if lines else ""
        if not key:
            raise ChorusError(f"{file}: the API key file is empty")
        if file.stat().st_mode & 0o077:
            err_console.print(f"warning: {file} is readable by other users (chmod 600 it)")
        return key
    if flag is not None:
        if not flag:
            raise ChorusError("--api-key is empty")
        return flag
    if env is not None:
        if not env.strip():
            raise ChorusError(f"${API_KEY_ENV} is set but empty")
        return env.strip()
    return None


@dataclass(frozen=True)
class Serve:
    """Serve a trained checkpoint over websockets (openpi's wire format), batching robots' queries."""

    checkpoint: tyro.conf.Positional[Path]  # a checkpoint or run directory (CHORUS or diffusion baseline)
    host: str = "127.0.0.1"  # bind address; localhost unless you mean to expose it
    port: int = 8000
    robot: str | None = None  # serve only this robot (one server per robot)
    #: require "Authorization: Api-Key <key>" on connect. A key on the command line shows in `ps`; prefer
    #: --api-key-file or the CHORUS_API_KEY environment variable
    api_key: str | None = None
    api_key_file: Path | None = None  # read the key from this file (its first line)
    max_batch: int = 8  # queries per forward pass at most
    window_ms: float = 5.0  # how long the first query of a batch waits for others
    max_connections: int = 64  # open sessions at most; more get HTTP 503
    idle_timeout_s: float = 120.0  # close a session that sends nothing for this long
    device: str = "cpu"
    #: multiply the sampler's starting noise by this (0, the default: each observation's deterministic
    #: chunk, as the reports evaluate; 1: π0.5's sampling; docs/serving.md)
    noise_scale: float = DEFAULT_NOISE_SCALE
    #: real-time chunking's maximum guidance weight β for queries that send their running chunk
    #: (``prev_actions``, ``delay``); 0 keeps only the frozen prefix (docs/serving.md)
    max_guidance: float = MAX_GUIDANCE

    def run(self) -> None:
        import logging

        from chorus import compute
        from chorus.eval.methods import method_of_checkpoint
        from chorus.serving.server import PolicyServer

        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
        api_key = resolve_api_key(self.api_key, self.api_key_file, os.environ.get(API_KEY_ENV))
        # loaded on the thread that will run every batch: torch work on two threads slows both (chorus.compute)
        load = method_of_checkpoint(self.checkpoint).load
        max_guidance = check_max_guidance(self.max_guidance)  # before the weights load
        policy = compute.run(load, self.checkpoint, device=self.device, noise_scale=self.noise_scale)
        if hasattr(policy, "max_guidance"):  # a CHORUS policy (a diffusion policy refuses stitching queries)
            policy.max_guidance = max_guidance
        server = PolicyServer(policy, host=self.host, port=self.port, robot=self.robot, api_key=api_key,
                              max_batch=self.max_batch, window_ms=self.window_ms,
                              max_connections=self.max_connections, idle_timeout_s=self.idle_timeout_s)  # fmt: skip
        robots = ", ".join(server.metadata["robots"])
        console.print(f"serving {self.checkpoint} ({robots}) on ws://{self.host}:{self.port} (GET /healthz)")
        with contextlib.suppress(KeyboardInterrupt):
            server.serve_forever()
