"""What a task declares a waiting robot waits for: its cue (audited by `chorus.sim.cues`)."""

from __future__ import annotations

from dataclasses import dataclass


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
