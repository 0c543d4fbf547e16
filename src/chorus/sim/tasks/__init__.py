"""Collaborative team tasks (each registers itself)."""

from chorus.sim.tasks import basket_lift as _basket_lift  # noqa: F401
from chorus.sim.tasks import handover as _handover  # noqa: F401
from chorus.sim.tasks import tape_measure as _tape_measure  # noqa: F401
from chorus.sim.tasks import three_robot_transport as _three_robot_transport  # noqa: F401
from chorus.sim.tasks.base import Task, TaskConfig, get_task, list_tasks, register_task

__all__ = ["Task", "TaskConfig", "get_task", "list_tasks", "register_task"]
