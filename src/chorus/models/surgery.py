"""Changing a trained backbone's vision patch size while keeping everything it learned elsewhere.

Coarser patches mean fewer image tokens per camera and a proportionally cheaper prefix (the VLM's
cost is linear in tokens for its matrices, quadratic for attention). A patch of side ``q = k·p`` covers
k×k patches of the old side ``p``; the new patch kernel is the old kernel tiled k×k and divided by k², so
a new patch's embedding starts as the mean of its sub-patches' linear embeddings, and the new position
embeddings are the old grid average-pooled k×k. Every other weight (vision layers, projections, VLM,
action expert) is copied unchanged. The result is a starting point for more training, not a drop-in
replacement: the vision layers were trained on finer tokens.

>>> from chorus.models.config import get_model_config
>>> from chorus.models.pi05 import Pi05Model
>>> m = repatch_vision(Pi05Model(get_model_config("pi05_dummy")), 16)
>>> m.config.vision.patch_size, m.config.vision.num_tokens
(16, 4)
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F

from chorus.errors import ChorusError
from chorus.models.pi05 import Pi05Model


def repatch_vision(model: Pi05Model, patch_size: int) -> Pi05Model:
    """A new model with the vision tower's patches of side ``patch_size`` (a multiple of the current one
    that divides the image side); weights carried over as described above."""
    old = model.config.vision
    if patch_size <= 0 or patch_size % old.patch_size:
        raise ChorusError(
            f"patch size {patch_size} is not a multiple of the current {old.patch_size}: choose a multiple of "
            f"{old.patch_size} that divides the image side {old.image_size}"
        )
    if old.image_size % patch_size:
        raise ChorusError(
            f"patch size {patch_size} does not divide the image side {old.image_size}: choose a multiple of "
            f"{old.patch_size} that does"
        )
    if old.stem:
        raise ChorusError(
            "this tower has a convolutional stem; re-patching tiles a pixel kernel, so it takes towers without one"
        )
    k = patch_size // old.patch_size
    names = dict(model.config.names)
    if "vision" in names:
        names["vision"] = f"{names['vision'].split('/')[0]}/{patch_size}"
    config = model.config.replace(vision=dataclasses.replace(old, patch_size=patch_size), names=names)
    new = Pi05Model(config)
    state = {name: t.detach().clone() for name, t in model.state_dict().items()}
    kernel = state["vision.embeddings.patch_embedding.weight"]  # (W, 3, p, p)
    state["vision.embeddings.patch_embedding.weight"] = kernel.repeat(1, 1, k, k) / (k * k)  # (W, 3, q, q)
    pos = state["vision.embeddings.position_embedding.weight"]  # (g², W), row-major over the old g×g grid
    g = old.image_size // old.patch_size
    grid = pos.T.reshape(1, old.width, g, g)
    pooled = F.avg_pool2d(grid, k)  # (1, W, g/k, g/k)
    state["vision.embeddings.position_embedding.weight"] = pooled.reshape(old.width, -1).T.contiguous()
    with torch.no_grad():
        new.load_state_dict(state, strict=True)
    return new


def restem_vision(model: Pi05Model, stem: tuple[int, ...]) -> Pi05Model:
    """A new model whose vision tower sees through a convolutional stem of these channels (``()``: none),
    its token count unchanged. The stem and the patch conv after it start from a fresh initialisation
    (their input changed); every other weight, position embeddings included, is copied unchanged."""
    old = model.config.vision
    vision = dataclasses.replace(old, stem=tuple(stem))  # checks that the patch size allows the stem
    names = dict(model.config.names)
    if "vision" in names:
        names["vision"] = f"{names['vision'].split('+')[0]}+stem{'-'.join(str(c) for c in vision.stem)}"
    new = Pi05Model(model.config.replace(vision=vision, names=names))
    fresh = ("vision.embeddings.stem.", "vision.embeddings.patch_embedding.")
    state = new.state_dict()
    for name, t in model.state_dict().items():
        if not name.startswith(fresh):
            state[name] = t.detach().clone()
    with torch.no_grad():
        new.load_state_dict(state, strict=True)
    return new
