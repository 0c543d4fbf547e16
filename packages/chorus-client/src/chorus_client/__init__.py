"""Robot side of CHORUS: ``PolicyClient`` (websocket + msgpack-numpy) and ``ChunkExecutor``."""

from chorus_client.client import PolicyClient, PolicyError
from chorus_client.executor import ChunkExecutor, ExecutorStats, execution_chunk
from chorus_client.history import ObservationHistory
from chorus_client.msgpack_numpy import packb, unpackb

__all__ = [
    "ChunkExecutor",
    "ExecutorStats",
    "ObservationHistory",
    "PolicyClient",
    "PolicyError",
    "execution_chunk",
    "packb",
    "unpackb",
]
