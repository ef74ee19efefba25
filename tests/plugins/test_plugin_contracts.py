"""Declared plugin contracts (capabilities with defaults on the base classes) and errors a plugin author understands."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch import nn

from atlas.accumulators import ACCUMULATORS
from atlas.accumulators.base import Accumulator
from atlas.accumulators.mean import MeanAccumulator
from atlas.model.checkpoint import ConfigError, check_model_config, export_weights, load_model
from atlas.decoders import DECODERS, EncoderDecoder3d
from atlas.decoders.base import Decoder
from atlas.geometry.grid import VoxelGrid, scale_key
from atlas.heads import HEADS, Head, SemSegHead, TSDFHead
from atlas.model.module import PARTS_KEY, part_provenance
from atlas.runtime.registry import Registry, RegistryError, config_dir
from atlas.plugins.testing import ContractError, build_model, check_head_loss, check_outputs_saved, tiny_batch

REPO = Path(__file__).resolve().parents[2]


class FakeEntryPoint:
    def __init__(self, name, loader, dist="atlas-widgets", version="1.2.0"):
        self.name, self.value, self._loader = name, f"atlas_widgets.parts:{name}", loader
        self.dist = type("D", (), {"name": dist, "version": version})()

    def load(self):
        return self._loader()


@pytest.fixture(scope="module")
def scene(tiny_scenes):
    return tiny_scenes / "synth_0000"


class ProbeHead(Head):
    """A small correct head (occupancy logits at every scale); the subclasses below break one thing each."""

    order = 50
    pointwise = True

    def __init__(self, in_channels, scales):
        super().__init__(in_channels, scales)
        self.convs = nn.ModuleList(nn.Conv3d(c, 1, 1) for c in in_channels)

    def forward(self, decoded, context):
        vs = context["voxel_size_m"]
        return {scale_key("probe", vs * s): conv(x).float() for conv, x, s in zip(self.convs, decoded, self.scales)}

    def loss(self, outputs, targets, context):
        vs = context["voxel_size_m"]
        key = scale_key("probe", vs * self.scales[-1])
        target = (targets[scale_key("tsdf", vs * self.scales[-1])].abs() < 1).float()
        return {"probe/occ": nn.functional.binary_cross_entropy_with_logits(outputs[key], target)}

    def volumes_to_save(self, outputs):
        return {"probe": outputs[max(outputs, key=lambda k: outputs[k][0, 0].numel() if k.startswith("probe_") else 0)]}


class UnreducedLossHead(ProbeHead):
    def loss(self, outputs, targets, context):
        key = scale_key("probe", context["voxel_size_m"] * self.scales[-1])
        return {"unreduced/occ": outputs[key].abs()}  # forgot the .mean()


class FloatLossHead(ProbeHead):
    def loss(self, outputs, targets, context):
        return {"float/occ": 0.25}


class DropsChannelHead(ProbeHead):
    def forward(self, decoded, context):
        return {k: v[:, 0] for k, v in super().forward(decoded, context).items()}  # (B, X, Y, Z)


class HalfSizeSaveHead(ProbeHead):
    def volumes_to_save(self, outputs):
        coarse = sorted((k for k in outputs if k.startswith("probe_")), key=lambda k: outputs[k][0, 0].numel())[-2]
        return {"probe": outputs[coarse]}  # the scale-2 volume: half the grid size


class RaisingHead(ProbeHead):
    def forward(self, decoded, context):
        raise ZeroDivisionError("the head's own bug")


class ObservedRecorder(ProbeHead):
    seen: list = []

    def forward(self, decoded, context):
        ObservedRecorder.seen.append(context["observed"])
        return super().forward(decoded, context)


def _model_with(monkeypatch, name, cls, **kw):
    monkeypatch.setitem(HEADS._objects, name, cls)
    return build_model(["heads=[tsdf]", f"+heads.{name}={{}}"], **kw)


# -- declared capabilities and their defaults ---------------------------------------------
def test_capability_defaults_on_the_base_classes():
    assert (Head.order, Head.pointwise, Head.out_channels) == (100, False, 1)
    assert Accumulator.batch_keys == ()

    class Acc(Accumulator):
        def result(self):
            return "the result"

    assert Acc().aux_losses() == {} and Acc().take_result() == "the result"

    class Dec(Decoder):
        out_channels, scales = [4], [1]

        def forward(self, volume):
            return [volume]

    d = Dec()
    assert d.input_multiple == 1 and d.supports_tiling is False and d.fused_for_inference() is d
    with pytest.raises(NotImplementedError, match="supports_tiling"):
        next(iter(d.iter_tiles(torch.zeros(1, 4, 2, 2, 2))))


def test_builtin_parts_declare_their_capabilities():
    assert TSDFHead.pointwise and SemSegHead.pointwise and TSDFHead.out_channels == 1
    semseg = SemSegHead([8, 4], [2, 1], num_classes=7)
    assert semseg.out_channels == 7
    dec = EncoderDecoder3d(4, channels=(4, 8), encoder_blocks=(1, 1), decoder_blocks=(1,))
    assert dec.supports_tiling and dec.input_multiple == 2 and dec.fused_for_inference() is not dec
    assert isinstance(MeanAccumulator(), Accumulator)
    rp = ACCUMULATORS.build({"name": "ray_placement"})
    assert rp.batch_keys == ("depths",) and rp.aux_losses() == {}
    import atlas.decoders.encoder_decoder as ed

    assert not hasattr(ed, "_POINTWISE_HEADS")
    for path in ("atlas/model/module.py", "atlas/inference/reconstruction.py"):
        assert "hasattr(" not in (REPO / path).read_text(), path


def test_a_class_that_does_not_inherit_gets_the_defaults_or_a_clear_error(monkeypatch):
    class PlainHead(nn.Module):  # no Head base: still built, with the declared defaults
        def __init__(self, in_channels, scales):
            super().__init__()

        def forward(self, decoded, context):
            return {}

    monkeypatch.setitem(HEADS._objects, "plain", PlainHead)
    head = HEADS.build({"name": "plain"}, in_channels=[4], scales=[1])
    assert (head.order, head.pointwise, head.out_channels, head.loss({}, {}, {})) == (100, False, 1, {})

    class NotAModule:
        def __init__(self, in_channels, scales):
            pass

    monkeypatch.setitem(HEADS._objects, "not_module", NotAModule)
    with pytest.raises(TypeError, match=r"'not_module'.*not a torch.nn.Module.*inherit from atlas.heads.Head"):
        HEADS.build({"name": "not_module"}, in_channels=[4], scales=[1])

    class HalfAccumulator(nn.Module):
        def out_channels(self, c):
            return c

        def reset(self, grid, device=None):
            pass

    monkeypatch.setitem(ACCUMULATORS._objects, "half", HalfAccumulator)
    with pytest.raises(TypeError, match=r"'half'.*lacks add, result.*inherit from atlas.accumulators.Accumulator"):
        ACCUMULATORS.build({"name": "half"})

    class TilingDecoder(nn.Module):  # not a Decoder, but defines iter_tiles: tiling is on
        out_channels, scales = [4], [1]

        def __init__(self, in_channels):
            super().__init__()

        def forward(self, volume):
            return [volume]

        def iter_tiles(self, volume, tile_size=(64, 64, 128)):
            yield (slice(0, 2),) * 3, [volume]

    monkeypatch.setitem(DECODERS._objects, "tiling", TilingDecoder)
    dec = DECODERS.build({"name": "tiling"}, in_channels=4)
    assert dec.supports_tiling and dec.input_multiple == 1 and dec.fused_for_inference() is dec


# -- errors a plugin author understands -----------------------------------------------
def test_head_yaml_without_package_line_is_named(tmp_path):
    cfg = build_model().cfg
    bad = dict(cfg, heads={"tsdf": {}, "loss_weight": 0.1})
    with pytest.raises(ConfigError, match=r"(?s)'heads' config group.*heads.loss_weight = 0.1.*# @package heads"):
        check_model_config(bad, "the model config")


def test_head_yaml_without_package_line_names_the_file_in_a_hydra_job(tmp_path):
    from hydra import compose, initialize_config_dir
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import open_dict

    from atlas.model.module import AtlasModel
    from atlas.plugins.testing import TINY_OVERRIDES
    from atlas.training.run import model_config

    (tmp_path / "heads").mkdir()
    (tmp_path / "heads" / "occupancy.yaml").write_text("loss_weight: 0.1\n")  # no '# @package heads.occupancy'
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose("train", overrides=[*TINY_OVERRIDES, "heads=[tsdf,occupancy]", f"hydra.searchpath=[file://{tmp_path}]"],
                      return_hydra_config=True)
    HydraConfig.instance().set_config(cfg)  # as in train.py's job
    with open_dict(cfg):
        del cfg["hydra"]
    try:
        with pytest.raises(ConfigError) as err:
            AtlasModel(model_config(cfg))
    finally:
        HydraConfig.instance().cfg = None
    msg = str(err.value)
    assert "heads/occupancy.yaml" in msg and "'# @package heads.occupancy'" in msg and "heads.loss_weight" in msg


@pytest.mark.parametrize("cls, error, match", [
    (UnreducedLossHead, ValueError, r"head 'bad' \(UnreducedLossHead\): loss 'unreduced/occ' has shape \(1, 1, .*reduced to a scalar"),
    (FloatLossHead, TypeError, r"head 'bad' \(FloatLossHead\): loss 'float/occ' is a float \(0.25\), not a tensor"),
])
def test_a_loss_that_is_not_a_scalar_tensor_names_head_and_key(monkeypatch, scene, cls, error, match):
    model = _model_with(monkeypatch, "bad", cls)
    batch = tiny_batch(model, scene)
    outputs, context = model(batch)
    with pytest.raises(error, match=match):
        model.losses(outputs, batch, context)
    with pytest.raises(error, match=match):
        model.training_step(batch, 0)


def test_a_one_element_loss_is_accepted_as_a_scalar(monkeypatch, scene):
    class OneElement(ProbeHead):
        def loss(self, outputs, targets, context):
            return {"one/occ": super().loss(outputs, targets, context)["probe/occ"].reshape(1)}

    model = _model_with(monkeypatch, "one", OneElement)
    batch = tiny_batch(model, scene)
    losses = model.losses(*model(batch)[:1], batch, model(batch)[1])
    assert losses["one/occ"].shape == () and torch.isfinite(model._step(batch, "val"))


def test_broken_entry_point_shows_the_real_import_error(monkeypatch):
    reg = Registry("widgets")

    def broken():
        raise ModuleNotFoundError("No module named 'scipyx'")

    with pytest.warns(RuntimeWarning, match="scipyx"):
        reg.load_plugins([FakeEntryPoint("never_registered_occ", broken)])
    with pytest.raises(RegistryError) as err:
        reg.get("never_registered_occ")
    msg = str(err.value)
    assert "No module named 'scipyx'" in msg and "atlas-widgets 1.2.0" in msg and "is installed" in msg

    # the same through a checkpoint's config: the import error, not "Install the plugin package"
    monkeypatch.setattr(HEADS, "_failed", [(FakeEntryPoint("never_registered_occ", broken), ModuleNotFoundError("No module named 'scipyx'"))])
    cfg = build_model().cfg
    with pytest.raises(RegistryError) as err:
        check_model_config(dict(cfg, heads={"tsdf": {}, "never_registered_occ": {}}), "checkpoint x.ckpt")
    msg = str(err.value)
    assert "head 'never_registered_occ'" in msg and "No module named 'scipyx'" in msg
    # the import error comes first, with "the plugin package is installed"; any install advice only after it
    assert "Fix that error (the plugin package is installed)" in msg
    assert msg.index("No module named 'scipyx'") < msg.find("Install the plugin package") or "Install the plugin package" not in msg


def test_check_head_catches_a_dropped_channel_axis(monkeypatch, scene):
    model = _model_with(monkeypatch, "bad", DropsChannelHead)
    with pytest.raises(ContractError, match=r"head 'bad': output 'probe_\d\d' has shape \(1, \d+, \d+, \d+\).*channel axis"):
        check_head_loss(model, "bad", tiny_batch(model, scene))


def test_check_head_wraps_the_heads_own_exceptions(monkeypatch, scene):
    model = _model_with(monkeypatch, "bad", RaisingHead)
    with pytest.raises(ContractError, match=r"head 'bad': its forward raised ZeroDivisionError: the head's own bug"):
        check_head_loss(model, "bad", tiny_batch(model, scene))


@pytest.mark.slow
def test_check_head_catches_a_saved_volume_of_half_the_grid_size(monkeypatch, scene, tmp_path):
    model = _model_with(monkeypatch, "bad", HalfSizeSaveHead)
    with pytest.raises(ContractError, match=r"head 'bad': volumes_to_save\(\)\['probe'\] has shape .*finest grid"):
        check_outputs_saved(model, "bad", scene, tmp_path)


# -- checkpoints record the distributions of their parts -----------------------------------
def test_checkpoint_records_distribution_and_version_of_each_part(tmp_path):
    model = build_model(["heads=[tsdf,semseg]"])
    ckpt = {}
    model.on_save_checkpoint(ckpt)
    parts = ckpt[PARTS_KEY]
    assert set(parts) == {"backbone", "accumulator", "decoder", "heads.tsdf", "heads.semseg"}
    for entry in parts.values():
        assert entry["distribution"] == "atlas-recon" and entry["version"]
    assert parts["heads.semseg"]["name"] == "semseg"
    if "normals" in HEADS:  # the example plugin, when installed (make setup)
        entry = part_provenance(dict(model.cfg, heads={"tsdf": {}, "normals": {}}))["heads.normals"]
        assert entry["distribution"] == "atlas-normals" and entry["version"]

    # a part that is not registered any more: the message names the distribution to install
    src = tmp_path / "m.ckpt"
    hp = dict(model.hparams)
    hp["cfg"] = dict(hp["cfg"], heads={"tsdf": {}, "never_registered_occ": {"name": "never_registered_occ"}})
    parts["heads.never_registered_occ"] = {"name": "never_registered_occ", "distribution": "atlas-occupancy", "version": "0.3.1"}
    torch.save({"state_dict": model.state_dict(), "hyper_parameters": hp, PARTS_KEY: parts}, src)
    with pytest.raises(RegistryError, match=r"head 'never_registered_occ'.*atlas-occupancy 0.3.1: pip install 'atlas-occupancy==0.3.1'"):
        load_model(src)
    good = tmp_path / "good.ckpt"
    torch.save({"state_dict": model.state_dict(), "hyper_parameters": dict(model.hparams), PARTS_KEY: ckpt[PARTS_KEY]}, good)
    assert PARTS_KEY in torch.load(export_weights(good, tmp_path / "w.ckpt"), weights_only=True)


# -- the observed mask in the heads' context -------------------------------------------
def test_heads_get_the_observed_mask(monkeypatch):
    model = _model_with(monkeypatch, "rec", ObservedRecorder).eval()
    grid = VoxelGrid((0.0, 0.0, 0.0), model.voxel_size_m, (16, 16, 8))
    volume = torch.randn(1, model.decoder.in_channels, 16, 16, 8)
    weight = torch.zeros(1, 1, 16, 16, 8)
    weight[..., :5, 3:, :] = 2.0
    # the accumulator's prior travels beside the volume (VolumeResult.prior); the model passes it on as it is
    prior = torch.rand(1, 2, 16, 16, 8) if model.accumulator.provides_prior else None
    ObservedRecorder.seen.clear()
    with torch.no_grad():
        _, context = model.decode(volume, [grid], weight, prior)
    assert context["prior"] is prior
    obs = context["observed"]
    assert obs.dtype == torch.bool and obs.shape == (1, 1, 16, 16, 8) and torch.equal(obs, weight > 0)
    assert ObservedRecorder.seen[-1] is obs
    with torch.no_grad():
        _, context = model.decode(volume, [grid], None, prior)
    assert context["observed"].all() and context["observed"].shape == (1, 1, 16, 16, 8)
    ObservedRecorder.seen.clear()
    with torch.no_grad():
        _, context = model.decode_tiled(volume, [grid], weight, tile_size=(8, 8, 8), prior=prior)
    assert torch.equal(context["observed"], weight > 0)
    assert len(ObservedRecorder.seen) == 4 and all(o.shape == (1, 1, 8, 8, 8) for o in ObservedRecorder.seen)


# -- conf/ ships with the package; one last.ckpt per run ----------------------------------
def test_the_configs_resolve_through_the_package():
    import atlas

    conf = config_dir()
    assert conf == Path(atlas.__file__).resolve().parent / "conf"
    assert (conf / "train.yaml").is_file() and (conf / "heads" / "tsdf.yaml").is_file()
    assert conf.resolve() == (REPO / "conf").resolve()  # in a checkout: the scripts' conf/
    text = (REPO / "pyproject.toml").read_text()
    assert '"atlas.conf" = ["*.yaml", "**/*.yaml"]' in text


@pytest.mark.slow
def test_a_training_run_writes_one_last_checkpoint(tiny_scenes, tmp_path):
    from conftest import compose_train, tiny_overrides

    from atlas.training.run import run_training

    out = tmp_path / "run"
    run_training(compose_train(tiny_overrides(tiny_scenes, out, "torch_threads=1")))
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["last.ckpt"]
    assert PARTS_KEY in torch.load(out / "checkpoints" / "last.ckpt", weights_only=True)
