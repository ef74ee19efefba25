"""The training step's speed-ups at equal numerics: 20 seeded float32 steps with and without them.

The CPU recipe's network without the ray cue (colour + variance) on a tiny room, whose float32
losses are exactly reproducible (tests/runtime/test_threads.py). The bf16 speed-ups are a change of
precision and are checked by learning curves instead (docs/performance.md).
"""

import torch

import atlas.heads.tsdf as tsdf_head
from atlas.plugins.testing import build_model, tiny_batch, tiny_scene, train_losses


def _conv_of_cat(conv, x, extra=None):
    """The heads' 1x1x1 convolution as it was computed before :func:`atlas.heads.base.pointwise_conv3d`."""
    return conv(torch.cat([x, extra.to(x.dtype)], dim=1) if extra is not None else x)


def _losses(scene, monkeypatch, channels_last=False, fused=False, matmul_head=False, image_scale=1.0):
    with monkeypatch.context() as m:
        if not matmul_head:
            m.setattr(tsdf_head, "pointwise_conv3d", _conv_of_cat)
        model = build_model(["backbone=colour", "accumulator=mean_variance",
                             f"decoder.channels_last={str(channels_last).lower()}",
                             f"optim.fused={str(fused).lower()}"], seed=3).train()
        batch = dict(tiny_batch(model, scene, num_frames=6))
        batch["images"] = batch["images"] * image_scale
        return train_losses(model, batch, model.configure_optimizers(), 20)


def _drift(a, b):
    return [abs(x - y) / abs(y) for x, y in zip(a, b)]


def test_twenty_float32_steps_with_the_speedups_against_the_plain_path(tmp_path, monkeypatch):
    """Fused Adam and the channels-last layout stay within 1e-3 of the plain path over 20 steps. The heads'
    matrix product sums each voxel's channels in another order (1e-7 relative), and this network amplifies any
    such rounding: scaling the input images by 1 + 1e-7 moves its 20-step losses by several per cent
    (measured 4e-2 to 7e-2 on an AMD EPYC). So the product must agree exactly until the amplification starts
    (2 steps) and then drift no more than those one-ulp perturbations of the input do."""
    scene = tiny_scene(tmp_path)
    plain = _losses(scene, monkeypatch)
    assert plain[-1] < plain[0]  # it learns
    fused_layout = _drift(_losses(scene, monkeypatch, channels_last=True, fused=True), plain)
    assert max(fused_layout) < 1e-3, [round(r, 6) for r in fused_layout]
    head = _drift(_losses(scene, monkeypatch, matmul_head=True), plain)
    control = max(max(_drift(_losses(scene, monkeypatch, image_scale=s), plain)) for s in (1 + 1e-7, 1 - 1e-7, 1 + 1e-6))
    assert max(head[:2]) < 1e-5 and max(head) <= 2 * control + 1e-3, ([round(r, 5) for r in head], round(control, 5))
