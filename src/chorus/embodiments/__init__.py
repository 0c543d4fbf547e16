"""Embodiment specs and their registry (see :mod:`chorus.embodiments.robots` for the shipped robots)."""

from chorus.embodiments import robots as robots
from chorus.embodiments.registry import (
    get_embodiment,
    is_registered,
    list_embodiments,
    register_embodiment,
    resolve_embodiment,
)
from chorus.embodiments.spec import MAX_DIM, Camera, Dim, EmbodimentSpec

__all__ = [
    "MAX_DIM",
    "Camera",
    "Dim",
    "EmbodimentSpec",
    "get_embodiment",
    "is_registered",
    "list_embodiments",
    "register_embodiment",
    "resolve_embodiment",
]
