"""Contract checks for plugin authors: call them from your own tests.

Each check builds what it needs on a tiny synthetic room (96x72 images,
16 cm voxels, a 16x16x8 training grid: seconds on a CPU) and raises
:class:`ContractError` naming the part and what is wrong::

    from atlas.plugins.testing import check_head

    def test_my_head_meets_the_contract(tmp_path):
        check_head("my_head", tmp_path)            # all four head checks below

The head checks, usable one by one:

* :func:`check_head_builds_from_yaml`: ``heads=[tsdf,<name>]`` composes (the
  YAML is found through the plugin's ``atlas.configs`` entry point) and builds
  the registered class;
* :func:`check_head_loss`: the head's outputs are finite ``(B, C, X_i, Y_i,
  Z_i)`` tensors on the grids of the decoded scales their keys name, its
  losses are finite scalars and backpropagate into its parameters;
* :func:`check_checkpoint_roundtrip`: a checkpoint written and read back with
  :meth:`AtlasModel.load_from_checkpoint` gives the same outputs;
* :func:`check_outputs_saved`: what ``volumes_to_save`` and
  ``vertex_attributes`` return reaches the reconstruction's ``.npz`` and the
  mesh's vertex properties, and saved volumes are on the finest grid.

An exception raised by one of the head's own methods becomes a
:class:`ContractError` naming the head. The configs come from the package
(:func:`atlas.runtime.registry.config_dir`), so the checks work from an installed wheel.

For other parts: :func:`check_accumulator` (``reset`` / ``add`` / ``result``
shapes, ``out_channels``, the prior where ``provides_prior`` says so, chunked
no-grad accumulation equals one shot, gradients reach the features) and :func:`check_backbone` (output shape,
``stride`` and ``out_channels``). Decoders and datasets are exercised end to
end by :func:`check_head` with ``overrides`` selecting them
(``["decoder=my_decoder"]``, ``["data=my_data", ...]``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = [
    "TINY_OVERRIDES",
    "ContractError",
    "build_model",
    "check_accumulator",
    "check_backbone",
    "check_checkpoint_roundtrip",
    "check_head",
    "check_head_builds_from_yaml",
    "check_head_loss",
    "check_outputs_saved",
    "compose_config",
    "tiny_batch",
    "tiny_scene",
]

#: Hydra overrides of the tiny model the checks build (16 cm voxels, 16x16x8 grid, 6 frames of 64x48)
TINY_OVERRIDES = (
    "voxel_size_m=0.16",
    "grid_dims=[16,16,8]",
    "num_frames=6",
    "image_size=[64,48]",
    "decoder.channels=[8,16,32,64]",
    "data.num_workers=0",
    "out_dir=unused",  # the run's key (the model's config does not read it), never written to
)
_TINY_GT_SIZES = (0.16, 0.32, 0.64)


class ContractError(AssertionError):
    """A part does not meet the contract of its kind (the message says which part and how)."""


def _fail(part: str, problem: str) -> None:
    raise ContractError(f"{part}: {problem}")


# -- fixtures --------------------------------------------------------------------
def tiny_scene(root: str | Path, seed: int = 7) -> Path:
    """A tiny synthetic room ``<root>/synth_0000`` with GT at 16 / 32 / 64 cm (made once, then reused)."""
    from atlas.data.synthetic import generate_scenes

    return generate_scenes(Path(root), 1, seed=seed, gt_voxel_sizes_m=list(_TINY_GT_SIZES),
                           width=96, height=72, num_frames=24)[0]


def _conf_dir(conf_dir: str | Path | None) -> Path:
    from atlas.runtime.registry import config_dir

    path = Path(conf_dir) if conf_dir is not None else config_dir()  # shipped with the package
    if not (path / "train.yaml").is_file():
        raise FileNotFoundError(f"atlas.plugins.testing: no train.yaml in {path}; pass conf_dir= (the repository's conf/)")
    return path


def compose_config(overrides: Sequence[str] = (), conf_dir: str | Path | None = None):
    """The training config (``conf/train.yaml``) with :data:`TINY_OVERRIDES`, then ``overrides``."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(_conf_dir(conf_dir)), version_base="1.3"):
        return compose("train", overrides=[*TINY_OVERRIDES, *overrides])


def build_model(overrides: Sequence[str] = (), conf_dir: str | Path | None = None, seed: int = 0):
    """An untrained :class:`~atlas.model.module.AtlasModel` of the tiny config (seeded)."""
    from atlas.model.module import AtlasModel
    from atlas.training.run import model_config

    torch.manual_seed(seed)
    return AtlasModel(model_config(compose_config(overrides, conf_dir)))


def train_losses(model, batch, opt, steps: int = 20, bf16: bool = False) -> list[float]:
    """The total loss of each of ``steps`` training steps of ``model`` with ``opt``, in order.

    ``batch``: the batch of every step, or a function of the step index giving that step's batch.
    The forward pass and the loss run under CPU bf16 autocast when ``bf16``.
    """
    losses = []
    for i in range(int(steps)):
        b = batch(i) if callable(batch) else batch
        opt.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            outputs, context = model(b)
            loss = torch.stack([v.float() for v in model.losses(outputs, b, context).values()]).sum()
        loss.backward()
        opt.step()
        losses.append(float(loss))
    return losses


def tiny_batch(model, scene_dir: str | Path, num_frames: int = 6) -> dict[str, Any]:
    """One deterministic training batch (batch size 1) of ``scene_dir`` for ``model``, GT at its scales."""
    from atlas.data.scenes import SceneDataset, collate_samples

    scene_dir = Path(scene_dir)
    cfg = model.cfg
    ds = SceneDataset(str(scene_dir.parent), scenes=[scene_dir.name], split="val", num_frames=num_frames,
                      image_size=tuple(cfg.get("image_size") or (64, 48)), voxel_size_m=model.voxel_size_m,
                      grid_dims=tuple(cfg.get("grid_dims") or (16, 16, 8)), gt_voxel_sizes_m=model.gt_voxel_sizes_m)
    return collate_samples([ds[0]])


# -- heads ------------------------------------------------------------------------
def check_head_builds_from_yaml(name: str, overrides: Sequence[str] = (), conf_dir: str | Path | None = None):
    """Compose ``heads=[tsdf,<name>]`` and build the model; returns it.

    Fails when the head's YAML is not on the config search path, when the
    registered class is not what was built, or when the head is not a
    :class:`~atlas.heads.Head`.
    """
    from atlas.heads import HEADS, Head

    part = f"head {name!r}"
    heads = "heads=[tsdf]" if name == "tsdf" else f"heads=[tsdf,{name}]"
    try:
        cfg = compose_config([heads, *overrides], conf_dir)
    except Exception as err:
        raise ContractError(f"{part}: {heads} does not compose: {err} (is heads/{name}.yaml shipped "
                            "in the folder your 'atlas.configs' entry point names?)") from err
    if name not in cfg.heads:
        _fail(part, f"composed config has heads {list(cfg.heads)}; the YAML must start with '# @package heads.{name}'")
    cls = HEADS.get(name)
    model = build_model([heads, *overrides], conf_dir)
    head = model.heads[name]
    if not isinstance(head, cls) or not isinstance(head, Head):
        _fail(part, f"built {type(head).__name__}, expected a Head subclass registered as {name!r} ({cls})")
    return model


def _own_call(part: str, what: str, fn, *args):
    """``fn(*args)``, a head's own method: its exceptions become a :class:`ContractError` naming the head."""
    try:
        return fn(*args)
    except ContractError:
        raise
    except Exception as err:
        raise ContractError(f"{part}: its {what} raised {type(err).__name__}: {err}") from err


def _check_output_shapes(part: str, head, outputs: Mapping[str, Any], keys, batch: Mapping[str, Any]) -> None:
    """Each output ``<name>_<cm>`` is ``(B, C, X_i, Y_i, Z_i)`` on the grid of the decoded scale its key names."""
    from atlas.geometry.grid import parse_scale_key, voxel_size_cm

    B = len(batch["grids"])
    grid = batch["grids"][0]
    by_cm = {voxel_size_cm(grid.downsample(s).voxel_size_m): s for s in head.scales}
    for k in sorted(keys):
        v = outputs[k]
        if not torch.is_tensor(v):
            _fail(part, f"output {k!r} must be a (B, C, X, Y, Z) tensor, got {type(v).__name__}")
        try:
            s = by_cm.get(parse_scale_key(k).cm)
        except ValueError:
            s = None
        if s is None:
            _fail(part, f"output {k!r} does not name a decoded scale: name outputs scale_key(<name>, grid) for the "
                        f"grids of its scales {head.scales} (voxel sizes {sorted(by_cm)} cm)")
        want = (B, "C", *grid.downsample(s).dims)
        if v.dim() != 5 or v.shape[0] != B or tuple(v.shape[2:]) != tuple(want[2:]):
            _fail(part, f"output {k!r} has shape {tuple(v.shape)}, expected (B, C, X, Y, Z) = "
                        f"({B}, C, {', '.join(map(str, want[2:]))}) on the scale-{s} grid (keep the channel axis, "
                        f"e.g. C = 1)")


def check_head_loss(model, name: str, batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
    """The head's outputs are finite ``(B, C, X_i, Y_i, Z_i)`` tensors on the grids of the decoded scales,
    its losses are finite scalars and backpropagate into its parameters.

    Exceptions raised by the head's own ``forward`` or ``loss`` become a
    :class:`ContractError` naming the head.
    """
    part = f"head {name!r}"
    head = model.heads[name]
    model.train()
    model.zero_grad(set_to_none=True)
    seen: dict[str, set] = {}
    original = head.forward

    def recording(decoded, context):
        out = _own_call(part, "forward", original, decoded, context)
        if not isinstance(out, Mapping):
            _fail(part, f"forward must return a dict of outputs, got {type(out).__name__}")
        seen["keys"] = set(out)
        return out

    head.forward = recording
    try:
        outputs, context = model(batch)
    finally:
        del head.forward
    keys = seen.get("keys", set())
    if not keys:
        _fail(part, "forward returned no outputs")
    _check_output_shapes(part, head, outputs, keys, batch)
    for k in keys:
        v = outputs[k]
        if not torch.isfinite(v.float()).all():
            _fail(part, f"output {k!r} has non-finite values")
    losses = _own_call(part, "loss", head.loss, outputs, batch, context)
    if not isinstance(losses, Mapping):
        _fail(part, f"loss must return a dict {{'{name}/<what>': scalar tensor}}, got {type(losses).__name__}")
    if not losses:
        _fail(part, "loss returned no terms")
    for k, v in losses.items():
        if not torch.is_tensor(v) or v.numel() != 1:
            _fail(part, f"loss {k!r} must be a scalar tensor, got {type(v).__name__} {getattr(v, 'shape', '')}")
        if not torch.isfinite(v).all():
            _fail(part, f"loss {k!r} is not finite ({v.item()})")
        if "/" not in k:
            _fail(part, f"loss name {k!r} should read '<head>/<what>'")
    total = torch.stack([v.float().reshape(()) for v in losses.values()]).sum()
    if not total.requires_grad:
        _fail(part, "its losses do not depend on any parameter (no graph)")
    total.backward()
    params = [(n, p) for n, p in head.named_parameters() if p.requires_grad]
    grads = [p.grad for _, p in params if p.grad is not None]
    if params and not grads:
        _fail(part, "no gradient reached its parameters")
    if any(not torch.isfinite(g).all() for g in grads):
        _fail(part, "non-finite gradients in its parameters")
    if params and not any(g.abs().sum() > 0 for g in grads):
        _fail(part, "all gradients of its parameters are zero")
    model.zero_grad(set_to_none=True)
    return {k: v.detach() for k, v in losses.items()}


def check_checkpoint_roundtrip(model, name: str, batch: Mapping[str, Any], tmp_dir: str | Path):
    """Write a checkpoint, read it back without Hydra, compare the head's outputs; returns the loaded model."""
    import pytorch_lightning as pl

    from atlas.runtime.io import atomic_path
    from atlas.model.module import AtlasModel

    part = f"head {name!r}"
    path = Path(tmp_dir) / f"contract_{name}.ckpt"
    path.parent.mkdir(parents=True, exist_ok=True)
    from atlas.model.module import PARTS_KEY, part_provenance

    ckpt = {"state_dict": model.state_dict(), "hyper_parameters": dict(model.hparams),
            "pytorch-lightning_version": pl.__version__, PARTS_KEY: part_provenance(model.cfg)}
    with atomic_path(path) as tmp:
        torch.save(ckpt, tmp)
    try:
        loaded = AtlasModel.load_from_checkpoint(str(path), map_location="cpu", weights_only=True)
    except Exception as err:
        raise ContractError(f"{part}: the checkpoint does not load back: {type(err).__name__}: {err}") from err
    if name not in loaded.heads or type(loaded.heads[name]) is not type(model.heads[name]):
        _fail(part, f"the loaded model has heads {list(loaded.heads)}")
    model.eval()
    loaded.eval()
    with torch.no_grad():
        a, _ = model(batch)
        b, _ = loaded(batch)
    for k in a:
        if k not in b or a[k].shape != b[k].shape or not torch.allclose(a[k].float(), b[k].float(), atol=1e-5, rtol=1e-4):
            _fail(part, f"output {k!r} differs after the checkpoint round trip (state not saved in the state_dict?)")
    return loaded


def check_outputs_saved(model, name: str, scene_dir: str | Path, tmp_dir: str | Path,
                        expect_saved: bool = True) -> dict[str, list]:
    """Reconstruct ``scene_dir``; what the head returns to save must be in the ``.npz`` and the mesh.

    Returns ``{"npz": [...], "mesh": [...]}``, the keys the head contributed.
    With ``expect_saved`` (default) a head that saves nothing at all fails.
    A saved volume must be ``(B, ..., X, Y, Z)`` on the reconstruction's
    (finest) grid. Exceptions raised by ``volumes_to_save`` or
    ``vertex_attributes`` become a :class:`ContractError` naming the head.
    """
    from atlas.runtime.io import load_npz, read_ply
    from atlas.inference.reconstruction import reconstruct_scene, save_reconstruction

    part = f"head {name!r}"
    head = model.heads[name]
    got: dict[str, set] = {"npz": set(), "mesh": set()}
    vol_fn, attr_fn = head.volumes_to_save, head.vertex_attributes

    shapes: dict[str, tuple] = {}

    def volumes(outputs):
        out = _own_call(part, "volumes_to_save", vol_fn, outputs)
        for k, v in out.items():
            shapes[k] = tuple(getattr(v, "shape", ()))
        got["npz"].update(out)
        return out

    def attributes(outputs, vertices_m, grid, index):
        out = _own_call(part, "vertex_attributes", attr_fn, outputs, vertices_m, grid, index)
        for k, v in out.items():
            if len(np.asarray(v)) != len(vertices_m):
                _fail(part, f"vertex attribute {k!r} has {len(np.asarray(v))} values for {len(vertices_m)} vertices")
        got["mesh"].update(out)
        return out

    head.volumes_to_save, head.vertex_attributes = volumes, attributes
    try:
        rec = reconstruct_scene(model, str(scene_dir), num_frames=8, chunk_frames=4, log=lambda *_: None)
    finally:
        del head.volumes_to_save, head.vertex_attributes
    dims = tuple(rec.grid.dims)
    for k, shape in sorted(shapes.items()):
        if len(shape) < 4 or tuple(shape[-3:]) != dims:
            _fail(part, f"volumes_to_save()[{k!r}] has shape {shape}, expected (B, ..., X, Y, Z) on the "
                        f"reconstruction's finest grid, X, Y, Z = {dims} (save the finest scale, batch axis kept)")
    ply, npz = save_reconstruction(rec, str(Path(tmp_dir) / f"contract_{name}_rec"))
    arrays = load_npz(npz)
    for k in got["npz"]:
        if k not in arrays:
            _fail(part, f"volume {k!r} is missing from {npz}")
        if not np.isfinite(np.asarray(arrays[k], dtype=np.float64)).all():
            _fail(part, f"volume {k!r} in {npz} has non-finite values")
    if len(rec.vertices):
        mesh = read_ply(ply)
        for k in got["mesh"]:
            if k == "colors":
                if "colors" not in mesh:
                    _fail(part, f"its 'colors' did not reach {ply}")
            elif k not in mesh:
                _fail(part, f"vertex attribute {k!r} did not reach {ply} (names nx/ny/nz are read as normals)")
    if expect_saved and not (got["npz"] or got["mesh"]):
        _fail(part, "volumes_to_save and vertex_attributes returned nothing (pass expect_saved=False if intended)")
    return {k: sorted(v) for k, v in got.items()}


def check_head(name: str, tmp_dir: str | Path, overrides: Sequence[str] = (), conf_dir: str | Path | None = None,
               expect_saved: bool = True, scene_dir: str | Path | None = None) -> None:
    """All head checks, on ``scene_dir`` or a tiny synthetic room made under ``tmp_dir``.

    A given ``scene_dir`` needs ground truth at the tiny model's scales
    (16 / 32 / 64 cm, see :func:`tiny_scene`).
    """
    scene = Path(scene_dir) if scene_dir is not None else tiny_scene(Path(tmp_dir) / "scenes")
    model = check_head_builds_from_yaml(name, overrides, conf_dir)
    batch = tiny_batch(model, scene)
    check_head_loss(model, name, batch)
    loaded = check_checkpoint_roundtrip(model, name, batch, tmp_dir)
    check_outputs_saved(loaded, name, scene, tmp_dir, expect_saved=expect_saved)


# -- accumulators and backbones ---------------------------------------------------------
def _test_cameras(T: int, h: int, w: int):
    from atlas.geometry.grid import VoxelGrid

    grid = VoxelGrid((0.0, 0.0, 0.0), 0.2, (8, 8, 6))
    K = torch.tensor([[0.9 * w, 0.0, w / 2 - 0.3], [0.0, 0.9 * w, h / 2 - 0.2], [0.0, 0.0, 1.0]]).expand(T, 3, 3)
    poses = []
    for t in range(T):
        eye = np.array([-1.0 + 0.13 * t, 0.8 + 0.05 * t, 0.6])
        f = np.array([0.8, 0.8, 0.5]) - eye
        f /= np.linalg.norm(f)
        r = np.cross(f, [0.0, 0.0, 1.0])
        r /= np.linalg.norm(r)
        P = np.eye(4)
        P[:3, :3] = np.stack([r, np.cross(f, r), f], 1)
        P[:3, 3] = eye
        poses.append(P)
    return grid, K.contiguous(), torch.as_tensor(np.stack(poses), dtype=torch.float32)


def _result(part: str, acc):
    """``acc.result()`` as a :class:`~atlas.accumulators.base.VolumeResult` (a plain pair wrapped), or a ContractError."""
    from atlas.accumulators.base import volume_result

    try:
        return volume_result(acc.result(), acc)
    except (TypeError, ValueError) as err:
        raise ContractError(f"{part}: {err}") from err


def check_accumulator(acc, in_channels: int = 8, frames: int = 4, size_hw: tuple[int, int] = (12, 16)) -> None:
    """The accumulator contract (:mod:`atlas.accumulators.base`) on a few cameras looking into a small grid.

    ``result()`` returns a :class:`~atlas.accumulators.base.VolumeResult` (a plain ``(volume, weight)``
    pair is accepted and wrapped, as the model does); its ``prior`` is a finite ``(2, X, Y, Z)`` tensor
    exactly when the accumulator declares ``provides_prior``.
    """
    part = f"accumulator {type(acc).__name__}"
    h, w = size_hw
    grid, K, P = _test_cameras(frames, h, w)
    out_c = acc.out_channels(in_channels)
    if not isinstance(out_c, int) or out_c < 1:
        _fail(part, f"out_channels({in_channels}) must be a positive int, got {out_c!r}")
    g = torch.Generator().manual_seed(0)
    feats = torch.randn(frames, in_channels, h, w, generator=g)
    acc.reset(grid)
    acc.add(feats, K, P)
    result = _result(part, acc)
    volume, weight, prior = result.features, result.weight, result.prior
    if tuple(volume.shape) != (out_c, *grid.dims):
        _fail(part, f"result volume is {tuple(volume.shape)}, expected {(out_c, *grid.dims)} "
                    f"(VolumeResult.features: out_channels({in_channels}) channels)")
    if not (torch.isfinite(volume).all() and torch.isfinite(weight).all()):
        _fail(part, "non-finite values in the result")
    if not weight.max() > 0:
        _fail(part, "no voxel was seen by the test cameras")
    provides = bool(getattr(acc, "provides_prior", False))
    if provides != (prior is not None):
        _fail(part, f"declares provides_prior = {provides} but its result has "
                    f"{'no prior' if prior is None else 'a prior'}")
    if prior is not None and not torch.isfinite(prior).all():
        _fail(part, "non-finite values in the result's prior")
    acc.reset(grid)
    with torch.no_grad():
        for a in range(0, frames, 2):
            acc.add(feats[a:a + 2], K[a:a + 2], P[a:a + 2])
    chunked = _result(part, acc)
    v2, w2 = chunked.features, chunked.weight
    if not (torch.allclose(v2, volume, atol=1e-4, rtol=1e-4) and torch.allclose(w2, weight)):
        _fail(part, "adding the frames in chunks under no_grad differs from adding them at once")
    x = feats.clone().requires_grad_(True)
    acc.reset(grid)
    acc.add(x, K, P)
    v3 = _result(part, acc).features
    if not v3.requires_grad:
        _fail(part, "the result is not differentiable w.r.t. the features (no graph)")
    (v3 * torch.randn(v3.shape, generator=g)).sum().backward()
    if x.grad is None or not torch.isfinite(x.grad).all() or not x.grad.abs().sum() > 0:
        _fail(part, "the result is not differentiable w.r.t. the features")
    if getattr(acc, "fixed", False):  # a fixed accumulator's volume may be computed in the data loader
        def compute():
            acc.reset(grid)
            acc.add(feats, K, P)
            r = _result(part, acc)
            return (r.features, r.weight) + (() if r.prior is None else (r.prior,))

        _check_fixed(part, acc, compute)


def _check_fixed(part: str, module, compute) -> None:
    """A part that declares ``fixed``: no parameters, and the same result twice (no randomness, no state)."""
    if any(True for _ in module.parameters()):
        _fail(part, "declares fixed = True but has parameters (a fixed part has no weights)")
    module.train()
    with torch.no_grad():
        first, second = compute(), compute()
    first = first if isinstance(first, tuple) else (first,)
    second = second if isinstance(second, tuple) else (second,)
    if not all(torch.equal(a, b) for a, b in zip(first, second)):
        _fail(part, "declares fixed = True but two calls on the same input differ (randomness or state)")


def check_backbone(backbone, size_hw: tuple[int, int] = (32, 64)) -> None:
    """``forward((N, 3, H, W)) -> (N, out_channels, H / stride, W / stride)``, finite, differentiable."""
    part = f"backbone {type(backbone).__name__}"
    stride, out_c = getattr(backbone, "stride", None), getattr(backbone, "out_channels", None)
    if not isinstance(stride, int) or not isinstance(out_c, int):
        _fail(part, f"needs int attributes stride and out_channels, has {stride!r}, {out_c!r}")
    h, w = size_hw
    images = torch.rand(2, 3, h, w, generator=torch.Generator().manual_seed(0), requires_grad=True)
    backbone.train()
    feats = backbone(images)
    want = (2, out_c, math.ceil(h / stride), math.ceil(w / stride))
    if tuple(feats.shape) != want and tuple(feats.shape) != (2, out_c, h // stride, w // stride):
        _fail(part, f"output is {tuple(feats.shape)} for input {(2, 3, h, w)}, expected {want}")
    if not torch.isfinite(feats).all():
        _fail(part, "non-finite output")
    feats.float().square().mean().backward()
    if images.grad is None or not images.grad.abs().sum() > 0:
        _fail(part, "no gradient reaches the input (is the output detached?)")
    if getattr(backbone, "fixed", False):  # a fixed backbone's features may be computed in the data loader
        _check_fixed(part, backbone, lambda: backbone(images.detach()))
