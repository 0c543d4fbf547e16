"""The embodiment registry: look robots up by ``name`` (its default variant) or ``name/variant``.

Users register their own robots in a few lines::

    from chorus.embodiments import Camera, Dim, EmbodimentSpec, register_embodiment
    register_embodiment(EmbodimentSpec(name="ur5", variant="arm", token="<UR5>", control_hz=20,
        action=(...), state=(...), cameras=(Camera("top", 224, 224), Camera("wrist", 224, 224))))
"""

from __future__ import annotations

from chorus.embodiments.spec import EmbodimentSpec
from chorus.errors import EmbodimentError, did_you_mean

_REGISTRY: dict[str, EmbodimentSpec] = {}
_DEFAULT_VARIANT: dict[str, str] = {}


def register_embodiment(spec: EmbodimentSpec, *, default: bool = False, overwrite: bool = False) -> EmbodimentSpec:
    """Add ``spec`` under ``name/variant``; the first variant of a name (or ``default=True``) is its default."""
    if spec.key in _REGISTRY and not overwrite and _REGISTRY[spec.key] != spec:
        raise EmbodimentError(
            f"embodiment '{spec.key}' is already registered with another layout (pass overwrite=True)"
        )
    _REGISTRY[spec.key] = spec
    if default or spec.name not in _DEFAULT_VARIANT:
        _DEFAULT_VARIANT[spec.name] = spec.variant
    return spec


def get_embodiment(key: str) -> EmbodimentSpec:
    """The spec for ``name/variant``, or for ``name``'s default variant."""
    if "/" not in key and key in _DEFAULT_VARIANT:
        key = f"{key}/{_DEFAULT_VARIANT[key]}"
    if key not in _REGISTRY:
        known = sorted(_REGISTRY) + sorted(_DEFAULT_VARIANT)
        raise EmbodimentError(
            f"unknown embodiment '{key}'{did_you_mean(key, known)}; known: {', '.join(sorted(_REGISTRY))}"
        )
    return _REGISTRY[key]


def list_embodiments() -> list[EmbodimentSpec]:
    """All registered specs, sorted by key."""
    return [_REGISTRY[k] for k in sorted(_REGISTRY)]


def is_registered(key: str) -> bool:
    return key in _REGISTRY or key in _DEFAULT_VARIANT


def resolve_embodiment(key: str, stored: dict | None = None) -> EmbodimentSpec:
    """The spec stored beside the data (it describes the data as recorded), else the registered one.

    Team manifests store each robot's spec, so a dataset recorded with a user's own robot, or with a
    simulator's camera resolution, opens on a machine that never ran the registration code.
    """
    if stored is not None:
        spec = EmbodimentSpec.from_json(stored)
        if spec.key != key and get_embodiment(key).key != spec.key:
            raise EmbodimentError(f"stored spec is '{spec.key}' but the entry names '{key}'")
        return spec
    return get_embodiment(key)  # raises with a did-you-mean
