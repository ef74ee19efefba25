"""ScanNet: raw scenes -> prepared scenes, and the registered ``scannet`` dataset of prepared scenes.

:mod:`.labels` (metadata, NYU40 labels, the GT mesh), :mod:`.sources` (frames of a ``.sens`` or an export),
:mod:`.prepare_scene` (one scene), :mod:`.splits` (raw scene folders, official splits), :mod:`.jobs` (many
scenes in a process pool), :mod:`.dataset` (``ScanNetDataset``, registered as ``scannet``).
"""

from atlas.data.scannet.labels import aggregation_vertex_labels, read_label_tsv
from atlas.data.scannet.prepare_scene import prepare_scannet_scene
from atlas.data.scannet.jobs import prepare_scannet
from atlas.data.scannet.dataset import ScanNetDataset

__all__ = ["ScanNetDataset", "aggregation_vertex_labels", "prepare_scannet", "prepare_scannet_scene", "read_label_tsv"]
