"""The recognizer and its training views across a map update (`pram update`).

The recognizer of the previous map stays usable for the updated one: its checkpoint is stamped with
the updated map's key, and its head grows by the new landmarks' classes (zero weights and a bias far
below the others', so they are never predicted until `pram train` fine-tunes it); the classes of
landmarks left without points stay in the head and the localizer never makes them candidates. The
checkpoint carries what the updates since its training added (`UPDATE_KEY`: images, classes), which
`pram train` fine-tunes on. recognizer_views.h5 is copied without the views of removed images.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import torch

from ..features.io import copy_groups, list_feature_names
from ..io_utils import atomic_path
from .model import read_checkpoint

UPDATE_KEY = "pending_update"  # in recognizer.pt: what the updates since its training changed
NEW_CLASS_BIAS_MARGIN = 20.0  # a new class's bias sits this far below the lowest trained one


def pending_update(ckpt: dict[str, Any]) -> dict[str, Any] | None:
    """The record of the map updates since a checkpoint was trained (None: none)."""
    rec = ckpt.get(UPDATE_KEY)
    return rec if isinstance(rec, dict) else None


def adapt_recognizer(src: Path, dst: Path, map_key: str, num_classes: int, added_images: list[str],
                     removed_images: set[str], rename: Callable[[str], str] | None = None) -> dict[str, Any]:
    """recognizer.pt of the previous map -> dst for the updated one (map key map_key, num_classes
    classes; grown, never shrunk), with the update record: the images added since its training (minus
    removed ones, renamed where a single-scene map became multi-scene) and the classes added. Returns
    the record."""
    ckpt = read_checkpoint(src)
    state = ckpt["state_dict"]
    w, b = state["head.weight"], state["head.bias"]
    old = int(b.numel())
    if num_classes < old:
        raise ValueError(f"the updated map has {num_classes - 1} landmarks, fewer than the recognizer's {old - 1}")
    if num_classes > old:
        extra = num_classes - old
        state["head.weight"] = torch.cat([w, torch.zeros(extra, w.shape[1], dtype=w.dtype)])
        state["head.bias"] = torch.cat([b, torch.full((extra,), float(b.min()) - NEW_CLASS_BIAS_MARGIN, dtype=b.dtype)])
    ckpt["config"] = {**ckpt["config"], "num_classes": int(num_classes)}
    rename = rename or (lambda n: n)
    prev = pending_update(ckpt) or {"added_images": [], "new_classes": [], "trained_classes": old}
    images = [rename(n) for n in prev["added_images"] if n not in removed_images]
    images += [n for n in added_images if n not in images]
    record = {"added_images": images, "new_classes": list(range(int(prev["trained_classes"]), int(num_classes))),
              "trained_classes": int(prev["trained_classes"]), "updates": int(prev.get("updates", 0)) + 1,
              "trained_for": prev.get("trained_for", ckpt.get("map_id"))}
    ckpt[UPDATE_KEY] = record
    ckpt["map_id"] = map_key
    with atomic_path(dst) as tmp:
        torch.save(ckpt, tmp)
    return record


def copy_views(src: Path, dst: Path, drop: set[str], rename: Callable[[str], str] | None = None) -> int:
    """recognizer_views.h5 (groups '<tag>/<k>/<image name>') without the views of the images `drop`, the
    others under their renamed image. Returns the views kept."""
    rename = rename or (lambda n: n)
    names = {}
    for key in list_feature_names(src):
        tag, k, image = key.split("/", 2)
        if image not in drop:
            names[key] = f"{tag}/{k}/{rename(image)}"
    return copy_groups(src, dst, names, desc="views")
