"""Semantic classes: NYU40 ids as used by ScanNet, and the ScanNet-20 benchmark subset.

Label volumes and label images hold NYU40 ids 1..40 with 0 = unlabelled; the
semantic head predicts ``NUM_NYU40_LOGITS = 41`` logits (0 included, ignored
by the loss).
"""

from __future__ import annotations

import colorsys
from typing import List

import numpy as np

NYU40_CLASSES: List[str] = [
    "unlabelled", "wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window",
    "bookshelf", "picture", "counter", "blinds", "desk", "shelves", "curtain", "dresser", "pillow",
    "mirror", "floor mat", "clothes", "ceiling", "books", "refrigerator", "television", "paper",
    "towel", "shower curtain", "box", "whiteboard", "person", "night stand", "toilet", "sink",
    "lamp", "bathtub", "bag", "otherstructure", "otherfurniture", "otherprop",
]
NUM_NYU40_LOGITS = len(NYU40_CLASSES)  # 41
IGNORE_LABEL = 0

#: NYU40 ids of the ScanNet-20 benchmark classes
SCANNET20_IDS: List[int] = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39]

NYU40_ID = {name: i for i, name in enumerate(NYU40_CLASSES)}

#: a reconstruction's semantic mesh and its legend: ``<scene>_semantic.ply``, ``<scene>_semantic_legend.png``
SEMANTIC_SUFFIX = "_semantic"


def label_colors(num_classes: int = NUM_NYU40_LOGITS) -> np.ndarray:
    """A fixed, well-separated RGB palette, ``(num_classes, 3)`` uint8; class 0 is grey."""
    colors = np.zeros((num_classes, 3), dtype=np.uint8)
    colors[0] = (128, 128, 128)
    golden = 0.618033988749895
    for i in range(1, num_classes):
        h = (i * golden) % 1.0
        s = 0.55 + 0.35 * ((i * 7) % 3) / 2.0
        v = 0.95 - 0.3 * ((i * 5) % 2)
        colors[i] = np.round(np.array(colorsys.hsv_to_rgb(h, s, v)) * 255).astype(np.uint8)
    return colors


def write_legend(path, labels: np.ndarray, title: str = "NYU40 classes") -> None:
    """A PNG legend (matplotlib) of the classes in ``labels`` (NYU40 ids), most frequent first, in the palette
    of :func:`label_colors`, with each class's share of the labels; written atomically."""
    import os
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    labels = np.asarray(labels, dtype=np.int64).reshape(-1)
    ids, counts = np.unique(labels, return_counts=True)
    order = np.argsort(-counts, kind="stable")
    palette = label_colors(max(NUM_NYU40_LOGITS, int(ids.max(initial=0)) + 1)) / 255.0
    total = max(int(counts.sum()), 1)
    handles = [Patch(color=palette[ids[i]], label=f"{NYU40_CLASSES[ids[i]] if ids[i] < len(NYU40_CLASSES) else ids[i]} "
                                                  f"({100.0 * counts[i] / total:.1f} %)") for i in order]
    fig = plt.figure(figsize=(2.8, 0.3 * max(len(handles), 1) + 0.6))
    fig.legend(handles=handles, loc="center", frameon=False, title=title, fontsize=9)
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
    os.replace(tmp, path)
