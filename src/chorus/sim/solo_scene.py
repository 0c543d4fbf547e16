"""How hard a pretraining scene makes finding its object (light: the command line imports it)."""

from __future__ import annotations

from dataclasses import dataclass

from chorus.errors import ChorusError

MAX_DISTRACTORS = 3


@dataclass(frozen=True)
class SoloScene:
    """How a pretraining scene is made harder to find in (the default is the original corpus)."""

    object_scale: float = 1.0  # size of the object to find (the ball, the object to pick or push)
    distractors: int = 0  # other-coloured objects of the same kind elsewhere on the desk (not in drawer)
    #: name the colours in the instruction; off, "reach the ball": with one object to find the words then
    #: name nothing the pixels do not, so no word can stand for where the object is (needs no distractors)
    colour_words: bool = True

    def __post_init__(self) -> None:
        if not 0.5 <= self.object_scale <= 2.5:
            raise ChorusError(f"object-scale must be within [0.5, 2.5] (got {self.object_scale})")
        if not 0 <= self.distractors <= MAX_DISTRACTORS:
            raise ChorusError(f"distractors must be within [0, {MAX_DISTRACTORS}] (got {self.distractors})")
        if self.distractors and not self.colour_words:
            raise ChorusError("distractors need colour words: without them the instruction names no one object")
