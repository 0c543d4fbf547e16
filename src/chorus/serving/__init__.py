"""The policy server: websocket + msgpack-numpy frames (openpi's wire format), micro-batching robots."""

from chorus.serving.batcher import MicroBatcher
from chorus.serving.server import PolicyServer

__all__ = ["MicroBatcher", "PolicyServer"]
