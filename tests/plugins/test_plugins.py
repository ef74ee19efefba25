"""A head registered through a (fake) entry point, with its YAML on a plugin search path, trains."""


import pytest
import torch
import torch.nn.functional as F

import atlas.runtime.registry as registry
from atlas.geometry.grid import scale_key
from atlas.heads import HEADS, Head
from atlas.training.run import run_training

from conftest import compose_train, tiny_overrides

pytestmark = pytest.mark.slow


class OccupancyHead(Head):
    """Test plugin: per-scale occupancy logits, BCE against (|tsdf*| < 1)."""

    order = 50

    def __init__(self, in_channels, scales, loss_weight=0.5):
        super().__init__(in_channels, scales)
        self.convs = torch.nn.ModuleList(torch.nn.Conv3d(c, 1, 1) for c in in_channels)
        self.loss_weight = loss_weight

    def forward(self, decoded, context):
        vs = context["voxel_size_m"]
        return {scale_key("occ", vs * s): conv(x).float() for conv, x, s in zip(self.convs, decoded, self.scales)}

    def loss(self, outputs, targets, context):
        vs = context["voxel_size_m"]
        out = {}
        for s in self.scales:
            target = (targets[scale_key("tsdf", vs * s)].abs() < 1).float()
            out[f"occ/{int(round(vs * s * 100)):02d}"] = self.loss_weight * F.binary_cross_entropy_with_logits(
                outputs[scale_key("occ", vs * s)], target)
        return out


class FakeEntryPoint:
    def __init__(self, name, value, loader=None):
        self.name, self.value, self._loader = name, value, loader
        self.dist = type("D", (), {"name": "atlas-occupancy-plugin"})()

    def load(self):
        return self._loader() if self._loader else None


def test_plugin_head_from_entry_point_trains(tiny_scenes, tmp_path, monkeypatch):
    conf = tmp_path / "plugin_conf" / "heads"
    conf.mkdir(parents=True)
    (conf / "occupancy.yaml").write_text("# @package heads.occupancy\nloss_weight: 0.25\n")

    def load_plugin():
        HEADS.add("occupancy", OccupancyHead)

    fake = {
        "atlas.heads": [FakeEntryPoint("occupancy", "atlas_occ:OccupancyHead", load_plugin)],
        "atlas.configs": [FakeEntryPoint("occupancy", f"file://{tmp_path / 'plugin_conf'}")],
    }
    monkeypatch.setattr(registry, "_entry_points", lambda group: fake.get(group, []))
    monkeypatch.setattr(HEADS, "_plugins_loaded", False)
    cfg = compose_train(tiny_overrides(tiny_scenes, tmp_path / "train", "heads=[tsdf,occupancy]"))
    assert cfg.heads.occupancy.loss_weight == 0.25
    run_training(cfg)
    metrics = next((tmp_path / "train" / "csv").rglob("metrics.csv")).read_text()
    assert "train/occ/16" in metrics


def test_config_entry_points_accept_a_bare_package_name(monkeypatch):
    import atlas.runtime.registry as registry

    eps = {"atlas.configs": [FakeEntryPoint("a", "my_plugin.conf"), FakeEntryPoint("b", "file:///opt/conf"),
                             FakeEntryPoint("c", " pkg://other.conf ")]}
    monkeypatch.setattr(registry, "_entry_points", lambda group: eps.get(group, []))
    assert registry.plugin_config_search_paths() == ["pkg://my_plugin.conf", "file:///opt/conf", "pkg://other.conf"]
