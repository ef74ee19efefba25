"""Label spreading through the surface band (SemSegHead label_spread) against a slow breadth-first reference."""

from collections import deque

import numpy as np
import pytest
import torch

from atlas.geometry.grid import VoxelGrid, context_keys, scale_key
from atlas.heads.semseg import SemSegHead, spread_labels

STEPS = ((-1, 0, 0), (1, 0, 0), (0, -1, 0), (0, 1, 0), (0, 0, -1), (0, 0, 1))


def _reference(labels, band, steps):
    """Per voxel: the labels of the labelled voxels at the least face-step distance through the band (<= steps)."""
    X, Y, Z = labels.shape
    best = {}
    for src in zip(*np.nonzero(labels > 0)):
        dist = {src: 0}
        queue = deque([src])
        while queue:
            v = queue.popleft()
            if dist[v] == steps:
                continue
            for d in STEPS:
                w = (v[0] + d[0], v[1] + d[1], v[2] + d[2])
                if not (0 <= w[0] < X and 0 <= w[1] < Y and 0 <= w[2] < Z) or w in dist:
                    continue
                if not band[w] or labels[w] != 0:  # only unlabelled band voxels are entered
                    continue
                dist[w] = dist[v] + 1
                queue.append(w)
        for w, k in dist.items():
            if k == 0:
                continue
            if w not in best or k < best[w][0]:
                best[w] = (k, {int(labels[src])})
            elif k == best[w][0]:
                best[w][1].add(int(labels[src]))
    return best


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("steps", [1, 2, 3])
def test_spread_matches_breadth_first_reference(seed, steps):
    rng = np.random.default_rng(seed)
    shape = (7, 6, 5)
    band = rng.random(shape) < 0.6
    labels = np.where(rng.random(shape) < 0.12, rng.integers(1, 5, shape), 0)
    labels[rng.random(shape) < 0.05] = -1  # ignored voxels stay as they are and carry nothing
    got = spread_labels(torch.as_tensor(labels), torch.as_tensor(band), steps).numpy()
    ref = _reference(labels, band, steps)
    for v in np.ndindex(shape):
        if v in ref:
            assert got[v] in ref[v][1], (v, got[v], ref[v])
        else:
            assert got[v] == labels[v], v


def test_spread_fills_a_band_from_its_labelled_plane():
    # a floor: labelled plane at z = 3 inside a band z = 1..5; two steps label the whole band, one step z = 2..4
    labels = torch.zeros(1, 4, 4, 8, dtype=torch.long)
    labels[..., 3] = 2
    band = torch.zeros_like(labels, dtype=torch.bool)
    band[..., 1:6] = True
    one = spread_labels(labels, band, 1)
    two = spread_labels(labels, band, 2)
    assert (one[..., 2:5] == 2).all() and (one[..., [0, 1, 5, 6, 7]] == 0).all()
    assert (two[..., 1:6] == 2).all() and (two[..., [0, 6, 7]] == 0).all()
    assert torch.equal(spread_labels(labels, band, 0), labels)


def test_nearest_label_wins_at_a_corner():
    # a wall (label 1) at x = 0 and a floor (label 2) at z = 0; voxel (1, y, 3) is 1 step from the wall, 3 from the floor
    labels = torch.zeros(5, 3, 5, dtype=torch.long)
    labels[0, :, :] = 1
    labels[:, :, 0] = 2
    band = torch.ones_like(labels, dtype=torch.bool)
    out = spread_labels(labels, band, 4)
    assert (out[1, :, 3] == 1).all() and (out[3, :, 1] == 2).all()


def test_spread_is_refused_for_bad_input():
    with pytest.raises(ValueError, match="steps"):
        spread_labels(torch.zeros(2, 2, 2, dtype=torch.long), torch.ones(2, 2, 2, dtype=torch.bool), -1)
    with pytest.raises(ValueError, match="differ"):
        spread_labels(torch.zeros(2, 2, 2, dtype=torch.long), torch.ones(2, 2, 3, dtype=torch.bool), 1)
    with pytest.raises(ValueError, match="label_spread"):
        SemSegHead([8], [1], label_spread=1.5)


def test_head_loss_covers_the_spread_voxels():
    torch.manual_seed(0)
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.08, (4, 4, 8))
    ctx = {"voxel_size_m": 0.08}
    tsdf = torch.ones(1, 1, 4, 4, 8)
    tsdf[..., 1:6] = 0.5  # the band
    labels = torch.zeros(1, 4, 4, 8, dtype=torch.long)
    labels[..., 3] = 2
    logits = torch.randn(1, 5, 4, 4, 8, requires_grad=True)
    targets = {scale_key("tsdf", grid): tsdf, scale_key("labels", grid): labels}
    key = context_keys(ctx, "semseg", [1])[0]

    def loss(spread):
        head = SemSegHead([8], [1], num_classes=5, loss_weight=1.0, label_spread=spread)
        return next(iter(head.loss({key: logits}, targets, ctx).values()))

    lg = logits.permute(0, 2, 3, 4, 1)
    plane = torch.nn.functional.cross_entropy(lg[..., 3, :].reshape(-1, 5), torch.full((16,), 2))
    band = torch.nn.functional.cross_entropy(lg[..., 1:6, :].reshape(-1, 5), torch.full((80,), 2))
    assert torch.allclose(loss(0), plane)
    assert torch.allclose(loss(2), band)
    assert torch.equal(labels[..., 3], torch.full((1, 4, 4), 2))  # the targets are not changed in place
