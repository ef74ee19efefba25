"""The feature volume computed in the data loader (LoaderVolume) is the model's own, bit for bit."""

import pytest
import torch
from omegaconf import OmegaConf

from atlas.data.datamodule import Collate
from atlas.data.scenes import SceneDataset, collate_samples
from atlas.model.module import VOLUME_KEY, VOLUME_WEIGHT_KEY, AtlasModel
from atlas.training.loader_volume import LoaderVolume, loader_volume
from atlas.training.run import resolve_volume_in_loader, run_training

from conftest import TINY_VOXEL, compose_train, tiny_overrides


def _recipe(tiny_scenes, tmp_path, *extra):
    return compose_train(tiny_overrides(tiny_scenes, tmp_path, "experiment=synthetic_cpu", *extra))


def _batch(tiny_scenes, seed=0, n=2):
    ds = SceneDataset(str(tiny_scenes), scenes=["synth_0000", "synth_0001"], split="train", num_frames=6,
                      image_size=(64, 48), voxel_size_m=TINY_VOXEL, grid_dims=(16, 16, 8),
                      gt_voxel_sizes_m=[TINY_VOXEL, 2 * TINY_VOXEL, 4 * TINY_VOXEL])
    torch.manual_seed(seed)
    return collate_samples([ds[i] for i in range(n)])


def test_which_parts_are_fixed(tiny_scenes, tmp_path):
    recipe = AtlasModel(OmegaConf.to_container(_recipe(tiny_scenes, tmp_path), resolve=True))
    assert recipe.volume_is_fixed  # colour backbone + mean accumulator: no weights
    learned = AtlasModel(OmegaConf.to_container(_recipe(tiny_scenes, tmp_path, "backbone=light_fpn"), resolve=True))
    assert not learned.volume_is_fixed
    placed = AtlasModel(OmegaConf.to_container(_recipe(tiny_scenes, tmp_path, "accumulator=ray_placement"),
                                               resolve=True))
    assert not placed.volume_is_fixed
    with pytest.raises(ValueError, match="not fixed"):
        loader_volume(learned)


@pytest.mark.parametrize("dtype", [torch.bfloat16, None], ids=["bf16", "fp32"])
def test_loader_volume_equals_the_models_forward_bit_for_bit(tiny_scenes, tmp_path, dtype):
    """Training mode, grad on, under the training's autocast: the same volume, outputs and loss gradients,
    whether the volume comes from the model or from a LoaderVolume run on one thread."""
    torch.manual_seed(0)
    model = AtlasModel(OmegaConf.to_container(_recipe(tiny_scenes, tmp_path), resolve=True)).train()
    batch = _batch(tiny_scenes)

    def run(b):
        model.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=dtype or torch.bfloat16, enabled=dtype is not None):
            outputs, context = model(b)
            losses = model.losses(outputs, b, context)
            total = torch.stack([v.float() for v in losses.values()]).sum()
        total.backward()
        return outputs, total.detach(), {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}

    # the model's own path (BN buffers are restored between the two runs: both see the same statistics)
    buffers = {n: b.clone() for n, b in model.named_buffers()}
    out_a, loss_a, grads_a = run(batch)
    with torch.no_grad():
        for n, b in model.named_buffers():
            b.copy_(buffers[n])
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a loader process runs on one thread
    try:
        loaded = loader_volume(model, dtype)(dict(batch))
    finally:
        torch.set_num_threads(threads)
    assert loaded[VOLUME_KEY].dim() == 5 and loaded[VOLUME_KEY].shape[0] == 2
    assert "images" not in loaded and "images" in batch  # spent: not copied to the training process
    volumes = [model.accumulate(batch["images"][b], batch["intrinsics"][b], batch["cam_to_world"][b], g)
               for b, g in enumerate(batch["grids"])]
    assert torch.equal(loaded[VOLUME_KEY], torch.stack([v for v, _ in volumes]))
    assert torch.equal(loaded[VOLUME_WEIGHT_KEY], torch.stack([w for _, w in volumes]))
    out_b, loss_b, grads_b = run(loaded)
    assert torch.equal(loss_a, loss_b)
    shifted = run(dict(loaded, **{VOLUME_KEY: loaded[VOLUME_KEY].flip(2)}))[0]  # the model decodes the given volume
    assert not all(torch.equal(shifted[k], out_b[k]) for k in out_b)
    assert out_a.keys() == out_b.keys() and all(torch.equal(out_a[k], out_b[k]) for k in out_a)
    assert grads_a.keys() == grads_b.keys() and all(torch.equal(grads_a[k], grads_b[k]) for k in grads_a)


def test_collate_applies_the_batch_function_in_a_loader_process(tiny_scenes, tmp_path):
    model = AtlasModel(OmegaConf.to_container(_recipe(tiny_scenes, tmp_path), resolve=True))
    ds = SceneDataset(str(tiny_scenes), scenes=["synth_0000"], split="val", num_frames=6, image_size=(64, 48),
                      voxel_size_m=TINY_VOXEL, grid_dims=(16, 16, 8), gt_voxel_sizes_m=[TINY_VOXEL])
    fn = loader_volume(model, torch.bfloat16)
    here = Collate(fn)([ds[0]])
    loader = torch.utils.data.DataLoader(ds, batch_size=1, num_workers=1, collate_fn=Collate(fn))
    there = next(iter(loader))
    assert torch.equal(here[VOLUME_KEY], there[VOLUME_KEY])
    assert torch.equal(here[VOLUME_WEIGHT_KEY], there[VOLUME_WEIGHT_KEY])
    assert Collate()([ds[0]]).keys() == collate_samples([ds[0]]).keys()


def test_volume_in_loader_setting(tiny_scenes, tmp_path):
    model = AtlasModel(OmegaConf.to_container(_recipe(tiny_scenes, tmp_path), resolve=True))
    cpu = {"accelerator": "cpu", "precision": "bf16-mixed"}
    fn, why = resolve_volume_in_loader("auto", model, cpu)
    assert isinstance(fn, LoaderVolume) and fn.autocast_dtype == torch.bfloat16 and "data loader" in why
    fn, _ = resolve_volume_in_loader("auto", model, {"accelerator": "cpu", "precision": "32-true"})
    assert isinstance(fn, LoaderVolume) and fn.autocast_dtype is None
    assert resolve_volume_in_loader("false", model, cpu)[0] is None
    fn, why = resolve_volume_in_loader("auto", model, {"accelerator": "gpu", "precision": "bf16-mixed"})
    assert fn is None and "accelerator" in why
    assert isinstance(resolve_volume_in_loader(True, model, {"accelerator": "gpu", "precision": "bf16-mixed"})[0],
                      LoaderVolume)  # the user's choice
    fn, _ = resolve_volume_in_loader("auto", model, {"accelerator": "cpu", "precision": "16-mixed"})
    assert fn.autocast_dtype == torch.float16  # Lightning's 16-mixed autocast on the CPU
    fn, why = resolve_volume_in_loader("auto", model, {"accelerator": "cpu", "precision": "64-true"})
    assert fn is None and "64-true" in why
    with pytest.raises(ValueError, match="64-true"):
        resolve_volume_in_loader("true", model, {"accelerator": "cpu", "precision": "64-true"})
    learned = AtlasModel(OmegaConf.to_container(_recipe(tiny_scenes, tmp_path, "backbone=light_fpn"), resolve=True))
    assert resolve_volume_in_loader("auto", learned, cpu)[0] is None
    with pytest.raises(ValueError, match="not both fixed"):
        resolve_volume_in_loader("true", learned, cpu)
    with pytest.raises(ValueError, match="auto, true or false"):
        resolve_volume_in_loader("sometimes", model, cpu)


def test_training_with_the_volume_in_a_loader_process_gives_the_same_weights(tiny_scenes, tmp_path):
    """Two seeded steps of the recipe: the volume in the model, in the training process's loader and in a
    loader process give the same weights to the last bit."""
    import pytorch_lightning as pl

    class Keys(pl.Callback):
        def __init__(self):
            self.seen = []

        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
            self.seen.append(VOLUME_KEY in batch)

    weights = {}
    for name, extra in (("model", ["data.volume_in_loader=false"]), ("here", ["data.volume_in_loader=true"]),
                        ("worker", ["data.volume_in_loader=true", "data.num_workers=1"])):
        cfg = _recipe(tiny_scenes, tmp_path / name, "trainer.max_steps=2", "torch_threads=2", *extra)
        keys = Keys()
        ckpt = run_training(cfg, callbacks=[keys])
        assert keys.seen == [name != "model"] * 2  # where the volume was made
        weights[name] = torch.load(ckpt, map_location="cpu", weights_only=False)["state_dict"]
    for name in ("here", "worker"):
        assert weights[name].keys() == weights["model"].keys()
        for k in weights["model"]:
            assert torch.equal(weights[name][k], weights["model"][k]), (name, k)


def test_the_active_flag_reaches_a_running_loader_process(tiny_scenes, tmp_path):
    """Switched off in this process, a loader process's next batches come without a volume (the model then
    makes it); a pickled copy made outside process start-up keeps the value but not the link."""
    import pickle

    model = AtlasModel(OmegaConf.to_container(_recipe(tiny_scenes, tmp_path), resolve=True))
    ds = SceneDataset(str(tiny_scenes), scenes=["synth_0000"], split="val", num_frames=4, image_size=(64, 48),
                      voxel_size_m=TINY_VOXEL, grid_dims=(16, 16, 8), gt_voxel_sizes_m=[TINY_VOXEL],
                      samples_per_epoch=8)
    fn = loader_volume(model, torch.bfloat16)
    assert fn.active and fn.follow_cores is None
    loader = torch.utils.data.DataLoader(ds, batch_size=1, num_workers=1, collate_fn=Collate(fn), prefetch_factor=1)
    it = iter(loader)
    assert VOLUME_KEY in next(it)
    fn.active = False
    seen = [VOLUME_KEY in b for b in it]
    assert seen[-1] is False and seen == sorted(seen, reverse=True)  # at most the prefetched ones still have it
    copy = pickle.loads(pickle.dumps(fn))
    assert copy.active is False
    copy.active = True
    assert fn.active is False
    batch = collate_samples([ds[0]])
    assert VOLUME_KEY not in fn(dict(batch))  # off: the batch passes unchanged


def test_a_loader_process_makes_the_volume_only_while_a_core_is_free(tiny_scenes, tmp_path, monkeypatch):
    import atlas.training.run as run

    cfg = _recipe(tiny_scenes, tmp_path, "data.num_workers=1")
    model = AtlasModel(OmegaConf.to_container(cfg, resolve=True))
    monkeypatch.setattr(run, "available_cores", lambda: 2)
    before = torch.get_num_threads()
    try:
        for threads, active in ((2, False), (1, True)):
            torch.set_num_threads(threads)
            lines = []
            fn = run.build_datamodule(cfg, model, log=lines.append).collate.batch_fn
            assert fn.follow_cores == 2 and fn.active is active, (threads, lines)
            assert f"now: {'yes' if active else 'no'}" in lines[0]
            fn.threads_changed(3 - threads)  # what AdaptiveThreads reports when the load changes
            assert fn.active is not active
        fixed = run.build_datamodule(_recipe(tiny_scenes, tmp_path, "data.num_workers=1",
                                             "data.volume_in_loader=true"), model).collate.batch_fn
        assert fixed.active and fixed.follow_cores is None  # the user's choice: always
        fixed.threads_changed(2)
        assert fixed.active
    finally:
        torch.set_num_threads(before)
