"""Do the features of a trained 3D CNN carry the semantic classes? Heads of more capacity fitted on frozen features.

    python benchmarks/semantic_probe.py [ckpt=weights/real.ckpt] [samples=120] [steps=600]
        [out=benchmarks/results/semantic_probe.md]

The checkpoint's backbone, accumulator and 3D CNN are frozen. ``samples`` training samples of the synthetic
training rooms (``synth_0000`` .. ``synth_0055``, the recipe's random placement, 20 frames of 160x120, a
64x64x32 grid at 8 cm) are decoded once; their finest decoded features (16 channels at 8 cm), the 16 cm
features upsampled (32) and the ray cue's TSDF prior (2) are kept with the GT labels. Each probe is then fitted
for ``steps`` Adam steps (lr 1e-3, one sample per step) with the class-balanced cross-entropy of the recipe's
``semseg`` head (class balance 1) on the labelled surface voxels, and scored on 8 validation samples of the
held-out rooms (``synth_0056`` .. ``synth_0059``): voxel accuracy and the mean IoU over the classes present.

The probes: a linear map (a 1x1x1 convolution, what the ``semseg`` head is) of the finest features; the same
of every kept channel; three 3x3x3 convolutions (32 channels, batch norm, ReLU) then a linear map, on every
kept channel. If the larger heads do no better than the linear one, the classes are not in the features.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from torch import nn  # noqa: E402

from atlas.data.scenes import SceneDataset, collate_samples  # noqa: E402
from atlas.evaluation.semantic import confusion_matrix, iou_from_confusion  # noqa: E402
from benchmarks.common import machine_info  # noqa: E402
from atlas.model.module import AtlasModel, stack_results  # noqa: E402
from atlas.runtime.cli import tool_args  # noqa: E402
from atlas.runtime.io import write_text_atomic  # noqa: E402
from atlas.semantics.labels import NUM_NYU40_LOGITS  # noqa: E402

C = NUM_NYU40_LOGITS


def decoded_samples(model, ds, n):
    """``n`` samples of ``ds`` as (finest + upsampled 16 cm features + prior (fp16), labels (uint8), tsdf (fp16))."""
    out = []
    for i in range(n):
        b = collate_samples([ds[i]])
        with torch.no_grad():
            vol, _, prior = stack_results([model.accumulate(b["images"][0], b["intrinsics"][0],
                                                            b["cam_to_world"][0], b["grids"][0])])
            dec = model.decoder(vol)
        mid = F.interpolate(dec[-2], scale_factor=2, mode="nearest")[..., :dec[-1].shape[-3], :dec[-1].shape[-2],
                                                                        :dec[-1].shape[-1]]
        out.append((torch.cat([dec[-1][0], mid[0], prior[0]], 0).half(), b["labels_08"][0].to(torch.uint8),
                    b["tsdf_08"][0, 0].half()))
    return out


def fit_and_score(net, channels, train, val, steps):
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    for s in range(steps):
        x, lab, tsdf = train[s % len(train)]
        lab = lab.long()
        valid = (tsdf.float().abs() < 1) & (lab > 0)
        if not bool(valid.any()):
            continue
        logits = net(x[channels].float()[None])[0].permute(1, 2, 3, 0)[valid]
        y = lab[valid]
        weight = torch.bincount(y, minlength=C).float().clamp(min=1).pow(-1.0)
        loss = F.cross_entropy(logits, y, weight=weight)
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    classes = np.arange(1, C)  # class 0 (unlabelled) is never a target; predicting it is a miss ("other")
    conf = np.zeros((len(classes), len(classes) + 1), np.int64)
    with torch.no_grad():
        for x, lab, tsdf in val:
            valid = (tsdf.float().abs() < 1) & (lab > 0)
            pred = net(x[channels].float()[None])[0].argmax(0)
            conf += confusion_matrix(lab.long()[valid].numpy(), pred[valid].numpy(), classes)
    present = conf.sum(1) > 0
    return np.trace(conf[:, :-1]) / max(1, conf.sum()), float(iou_from_confusion(conf)[present].mean())


def conv_head(cin, width=32, layers=3):
    parts, c = [], cin
    for _ in range(layers):
        parts += [nn.Conv3d(c, width, 3, padding=1), nn.BatchNorm3d(width), nn.ReLU()]
        c = width
    return nn.Sequential(*parts, nn.Conv3d(width, C, 1))


def main(argv=None) -> None:
    args = tool_args(argv, {"ckpt": "weights/real.ckpt", "samples": 120, "steps": 600,
                            "out": "benchmarks/results/semantic_probe.md"}, __doc__)
    torch.manual_seed(0)
    model = AtlasModel.load_from_checkpoint(args["ckpt"], map_location="cpu").eval()
    kw = dict(num_frames=20, image_size=(160, 120), voxel_size_m=model.voxel_size_m, grid_dims=(64, 64, 32),
              gt_scales=model.gt_scales, pad_below_m=(0.25, 1.5))
    train_ds = SceneDataset("data/synthetic", [f"synth_{i:04d}" for i in range(56)], split="train",
                            samples_per_epoch=10**6, **kw)
    val_ds = SceneDataset("data/synthetic", [f"synth_{i:04d}" for i in range(56, 60)], split="val",
                          samples_per_epoch=8, **kw)
    t0 = time.perf_counter()
    train, val = decoded_samples(model, train_ds, int(args["samples"])), decoded_samples(model, val_ds, 8)
    k = train[0][0].shape[0]
    lines = [f"# Semantic probe of `{args['ckpt']}`", "",
             f"`python benchmarks/semantic_probe.py ckpt={args['ckpt']} samples={args['samples']} steps={args['steps']}`; "
             f"features of {len(train)} training samples decoded in {time.perf_counter() - t0:.0f} s on "
             f"{machine_info()['cpu']} (seconds: not a speed claim, other work may share the cores).", "",
             "| probe | voxel accuracy | mIoU (classes present) | s |", "|---|---|---|---|"]
    for name, net, channels in (("linear, finest features (16)", nn.Conv3d(16, C, 1), slice(0, 16)),
                                (f"linear, every kept channel ({k})", nn.Conv3d(k, C, 1), slice(0, k)),
                                (f"3 x 3x3x3 convs + linear, every kept channel ({k})", conv_head(k), slice(0, k))):
        t = time.perf_counter()
        acc, miou = fit_and_score(net, channels, train, val, int(args["steps"]))
        lines.append(f"| {name} | {acc:.3f} | {miou:.3f} | {time.perf_counter() - t:.0f} |")
        print(lines[-1], flush=True)
    text = "\n".join(lines) + "\n"
    write_text_atomic(Path(args["out"]), text)
    print(text)


if __name__ == "__main__":
    main()
