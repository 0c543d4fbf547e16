"""What a task declares a waiting robot waits for: its cue (audited by `chorus.sim.cues`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Cue:
    """``robot`` waits for ``event``, which ``shows`` (teammate robots, object bodies) make visible."""

    robot: str
    event: str
    shows: tuple[str, ...]
    text: str = ""  # what happens, in words
    after: str | None = None  # the event counts only once this one has happened (a put-down after the carry)

    @property
    def label(self) -> str:
        return f"{self.robot} waits for {self.event}"


@dataclass
class CueWatch:
    """When each of ``cues`` first fires, read from the world tick by tick: its event holds
    (``Task.cue_event``) once its prerequisite (``Cue.after``) has held. The cue audit and
    ``chorus eval grasps --close-cue`` time cues by it, so both read a cue the same way."""

    cues: Sequence[Cue]
    fired: dict[Cue, float] = field(default_factory=dict)  # cue -> the time it first fired
    _happened: set[str] = field(default_factory=set)  # prerequisite events that have held

    def update(self, task: Any, world: Any, t: float) -> list[Cue]:
        """The cues that fire at ``t`` (each fires once), in ``cues``' order."""
        for e in {c.after for c in self.cues if c.after is not None} - self._happened:
            if task.cue_event(world, e):
                self._happened.add(e)
        new = []
        for cue in self.cues:
            if cue in self.fired or (cue.after is not None and cue.after not in self._happened):
                continue
            if task.cue_event(world, cue.event):
                self.fired[cue] = t
                new.append(cue)
        return new
