"""Training entry point used by ``train.py`` (Hydra composes ``cfg``).

Reproducibility and resumption
------------------------------
Training samples form one seeded *stream*: stream position ``j`` (0, 1, 2, ...)
is dataset item ``perm_e[j mod N]`` of the permutation ``perm_e`` of epoch
``e = j // N`` (``N`` = samples per epoch, ``perm_e`` drawn from ``(seed, e)``),
and the random frame choice and placement of that item are drawn from a torch
generator seeded with ``(seed, j)`` alone. Optimizer step ``t`` consumes the
positions ``[t * G, (t + 1) * G)`` with ``G`` = batch size x gradient
accumulation x number of processes; process ``r`` of ``W`` takes the ``r``-th
slice of ``batch_size`` positions of every micro-batch. So:

* a run resumed from a checkpoint taken at step ``t`` (even mid-epoch, even
  after ``SIGKILL``) starts reading at position ``t * G``, exactly where the
  uninterrupted run would be, whatever the loader workers or the global RNG did;
* ``W`` processes with ``batch_size`` each see the same global batches as one
  process with ``batch_size`` and ``accumulate_grad_batches = W``.

``resume=auto`` resumes from ``<out_dir>/checkpoints/last.ckpt`` when it exists
(the usual setting for preemptible jobs) and starts afresh otherwise.

Configs
-------
The model is built from its own part of the config (:func:`model_config`:
:class:`atlas.model.config.ModelConfig`); the rest is the run's. Loggers (``logger``
group) and callbacks (``callbacks`` group: the periodic ``last.ckpt``, the non-finite step
policy of :mod:`atlas.training.nonfinite`) are instantiated by Hydra from their
``_target_``; the run adds its own bookkeeping (the final checkpoint, ``keep_checkpoints``,
the learning-rate monitor beside a logger, adaptive threads). Checkpoints carry the
model's config (``hyper_parameters.cfg``) and the run's whole resolved config
(``checkpoint["atlas_run"]``, :data:`atlas.model.checkpoint.RUN_KEY`).
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple

import pytorch_lightning as pl
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf, open_dict
from torch.utils.data import DataLoader, Dataset, Sampler

from atlas.model.checkpoint import RUN_KEY, AtomicCheckpointIO, load_initial_weights
from atlas.model.config import ModelConfig
from atlas.data.datamodule import AtlasDataModule
from atlas.runtime.io import ensure_writable_dir
from atlas.model.module import AtlasModel
from atlas.training.loader_volume import LoaderVolume, loader_volume
from atlas.runtime.adaptive import AdaptiveThreads
from atlas.runtime.precision import PRECISIONS, autocast_dtype, resolve_precision
from atlas.runtime.allocator import keep_freed_memory
from atlas.runtime.threads import apply_torch_threads, available_cores, resolve_num_workers

_MIX = 0x9E3779B97F4A7C15  # odd 64-bit constant used to derive independent seeds


def derive_seed(*parts: int) -> int:
    """A 63-bit seed that is a fixed function of the integers ``parts`` (order matters)."""
    h = 0x632BE59BD9B4E019
    for p in parts:
        h = (h ^ (int(p) & 0xFFFFFFFFFFFFFFFF)) * _MIX & 0xFFFFFFFFFFFFFFFF
        h ^= h >> 29
    return h & 0x7FFFFFFFFFFFFFFF


def model_config(cfg: DictConfig) -> dict:
    """The model's part of a training config, resolved, as the plain dict its checkpoints store
    (:meth:`atlas.model.config.ModelConfig.from_mapping`; the other keys are the run's)."""
    return ModelConfig.from_mapping(cfg).to_dict()


def _instantiate_group(cfg: DictConfig, group: str) -> List[Any]:
    """Each entry of the ``group`` mapping of ``cfg`` (``logger``, ``callbacks``) instantiated from its ``_target_``."""
    made: List[Any] = []
    for name, entry in (cfg.get(group) or {}).items():
        if entry is None:
            continue
        if not OmegaConf.is_dict(entry) or "_target_" not in entry:
            raise ValueError(f"{group}.{name} has no _target_ (the class or function that makes it; see "
                             f"conf/{group}/); its keys: {sorted(entry) if OmegaConf.is_dict(entry) else entry!r}")
        made.append(instantiate(entry))
    return made


def build_loggers(cfg: DictConfig) -> List[Any]:
    """The loggers of the ``logger`` group (``logger=[csv,wandb]``), instantiated by Hydra."""
    return _instantiate_group(cfg, "logger")


def build_callbacks(cfg: DictConfig) -> List[pl.Callback]:
    """The callbacks of the ``callbacks`` group (``callbacks=[checkpoint,nonfinite]``), instantiated by Hydra."""
    return _instantiate_group(cfg, "callbacks")


# -- the seeded sample stream ------------------------------------------------
class StreamSamples(Dataset):
    """Wraps a training dataset so item ``(j, index)`` is ``dataset[index]`` drawn with torch seeded by ``(seed, j)``.

    The wrapped dataset draws its randomness from torch's default generator
    (as :class:`atlas.data.scenes.SceneDataset` does); that generator is forked
    around each item, so the caller's RNG state is untouched. Each sample gets
    ``sample_id = j`` (its stream position).
    """

    def __init__(self, dataset: Dataset, seed: int) -> None:
        self.dataset = dataset
        self.seed = int(seed)

    def __len__(self) -> int:
        return len(self.dataset)  # type: ignore[arg-type]

    def __getitem__(self, item: Tuple[int, int]) -> Dict[str, Any]:
        position, index = int(item[0]), int(item[1])
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(derive_seed(self.seed, 1, position))
            sample = self.dataset[index]
        sample = dict(sample)
        sample["sample_id"] = position
        return sample


class StreamSampler(Sampler):
    """Yields ``(stream position, dataset index)`` pairs for one process, starting where training stands.

    Args:
        num_samples: dataset items per epoch ``N``.
        seed: seed of the per-epoch permutations.
        batch_size: samples per micro-batch of this process.
        rank, world_size: this process and the number of processes.
        accumulate: micro-batches per optimizer step.
        progress: object with an int attribute ``global_step`` (the trainer),
            read each time iteration starts; None starts at step 0.
        shuffle: permute each epoch (training) or keep ``0..N-1``.

    One pass (``len(self)`` pairs) covers ``N // (batch_size * world_size)``
    micro-batches; the stream itself never repeats a position.
    """

    def __init__(self, num_samples: int, seed: int, batch_size: int = 1, rank: int = 0, world_size: int = 1,
                 accumulate: int = 1, progress: Any = None, shuffle: bool = True) -> None:
        if num_samples < batch_size * world_size:
            raise ValueError(f"{num_samples} samples per epoch are fewer than one global batch "
                             f"({batch_size} x {world_size} processes)")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} outside world size {world_size}")
        self.num_samples = int(num_samples)
        self.seed = int(seed)
        self.batch_size = int(batch_size)
        self.rank = int(rank)
        self.world_size = int(world_size)
        self.accumulate = int(accumulate)
        self.progress = progress
        self.shuffle = shuffle
        self._perm_cache: Dict[int, List[int]] = {}

    @property
    def micro_batch_samples(self) -> int:
        """Samples of one micro-batch over all processes."""
        return self.batch_size * self.world_size

    def __len__(self) -> int:
        return (self.num_samples // self.micro_batch_samples) * self.batch_size

    def start_position(self) -> int:
        """First stream position of the next optimizer step (from ``progress.global_step``)."""
        step = int(getattr(self.progress, "global_step", 0) or 0) if self.progress is not None else 0
        return step * self.accumulate * self.micro_batch_samples

    def index_at(self, position: int) -> int:
        """Dataset index of stream position ``position``."""
        epoch, offset = divmod(int(position), self.num_samples)
        if not self.shuffle:
            return offset
        perm = self._perm_cache.get(epoch)
        if perm is None:
            g = torch.Generator().manual_seed(derive_seed(self.seed, 0, epoch))
            perm = torch.randperm(self.num_samples, generator=g).tolist()
            self._perm_cache = {epoch: perm}
        return perm[offset]

    def positions(self, start: int, count: int) -> Iterator[int]:
        """This process's stream positions, ``count`` of them, from global position ``start``."""
        mb, B = self.micro_batch_samples, self.batch_size
        first_micro = start // mb
        for i in range(count):
            micro, b = divmod(i, B)
            yield (first_micro + micro) * mb + self.rank * B + b

    def __iter__(self) -> Iterator[Tuple[int, int]]:
        for position in self.positions(self.start_position(), len(self)):
            yield position, self.index_at(position)


class StreamLoader(DataLoader):
    """The training :class:`DataLoader` over the seeded stream.

    Its position needs no saving (the sampler derives it from the trainer's
    step); ``state_dict`` records what defines the stream, so Lightning treats
    the loader as resumable mid-epoch and :meth:`load_state_dict` can warn when
    a run is resumed with a different seed, epoch length or batch split.
    """

    def state_dict(self) -> Dict[str, Any]:
        s = self.sampler
        return {"seed": s.seed, "num_samples": s.num_samples, "micro_batch_samples": s.micro_batch_samples,
                "accumulate": s.accumulate}

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        now = self.state_dict()
        changed = {k: (state.get(k), v) for k, v in now.items() if state.get(k) != v}
        if changed:
            warnings.warn("atlas: resuming with a different training sample stream "
                          + ", ".join(f"{k} {a} -> {b}" for k, (a, b) in changed.items())
                          + "; the run continues but will not match an uninterrupted one", RuntimeWarning,
                          stacklevel=2)


class ResumableDataModule(AtlasDataModule):
    """:class:`AtlasDataModule` whose training loader reads the seeded stream (see the module docstring).

    Lightning's distributed sampler must be off (``use_distributed_sampler=False``):
    the stream sampler splits the global batch between the processes itself.
    Validation loaders are unchanged (every process evaluates the whole set).
    """

    def __init__(self, *args: Any, seed: int = 0, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.seed = int(seed)

    def train_dataloader(self) -> DataLoader:
        trainer = self.trainer
        world = int(getattr(trainer, "world_size", 1) or 1) if trainer is not None else 1
        rank = int(getattr(trainer, "global_rank", 0) or 0) if trainer is not None else 0
        accumulate = int(getattr(trainer, "accumulate_grad_batches", 1) or 1) if trainer is not None else 1
        sampler = StreamSampler(len(self.train_set), self.seed, self.batch_size, rank, world, accumulate,
                                progress=trainer)
        return StreamLoader(StreamSamples(self.train_set, self.seed), batch_size=self.batch_size, sampler=sampler,
                            num_workers=self.num_workers, collate_fn=self.collate, drop_last=True,
                            persistent_workers=self.num_workers > 0, pin_memory=False)


def _trains_on_cpu(trainer_cfg: Mapping[str, Any]) -> bool:
    accelerator = str(trainer_cfg.get("accelerator", "auto")).lower()
    if accelerator == "auto":
        return not (torch.cuda.is_available() or
                    (getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available()))
    return accelerator == "cpu"


def resolve_trainer_precision(cfg: DictConfig, log=print) -> Optional[str]:
    """Decide ``trainer.precision: auto`` for the device the run trains on, in ``cfg`` itself (returns it).

    The checkpoints then carry the precision the run really used (:func:`atlas.runtime.precision.resolve_precision`:
    bf16-mixed where the CPU or GPU runs bf16 natively, else 32-true). Explicit values stay as given (a bf16
    one on a CPU without native bf16 warns).
    """
    if cfg.get("trainer") is None or cfg.trainer.get("precision") is None:
        return None
    tcfg = OmegaConf.to_container(cfg.trainer, resolve=True)
    device = "cpu" if _trains_on_cpu(tcfg) else "cuda"
    value = str(tcfg["precision"])
    chosen = resolve_precision(value, device, lightning=True, log=log)
    if value.strip().lower() == "auto":
        with open_dict(cfg):
            cfg.trainer.precision = chosen
    return str(cfg.trainer.precision)


def resolve_volume_in_loader(setting: Any, model: AtlasModel, trainer_cfg: Mapping[str, Any]
                             ) -> Tuple[Optional[LoaderVolume], str]:
    """``data.volume_in_loader`` (``auto`` / true / false) -> (the loader's :class:`LoaderVolume` or None, why).

    ``auto``: in the loader when the model's feature volume is fixed (:attr:`AtlasModel.volume_is_fixed`:
    the ``ncc`` backbone with the ``ray_cue`` accumulator, as in ``experiment=synthetic_cpu``), the training
    runs on the CPU (a GPU computes it faster in the model) and the precision is one whose autocast the
    loader can repeat (one of :data:`atlas.runtime.precision.PRECISIONS`: mixed, or full fp32). With a loader
    process the volume is then computed beside the step instead of inside it: ``num_workers: auto`` starts
    one beside a busy neighbour process.
    ``true`` insists (an error says why it cannot), ``false`` keeps it in the model.
    """
    text = "auto" if setting is None else str(setting).lower()
    if text not in ("auto", "true", "false"):
        raise ValueError(f"data.volume_in_loader must be auto, true or false, got {setting!r}")
    if text == "false":
        return None, "data.volume_in_loader=false"
    precision = trainer_cfg.get("precision", "32-true")
    problems = []
    if not model.volume_is_fixed:
        problems.append(f"backbone {type(model.backbone).__name__} / accumulator {type(model.accumulator).__name__} "
                        f"are not both fixed (weights or state)")
    try:
        dtype = autocast_dtype(precision)
    except ValueError:  # e.g. bf16-true, 64-true: not an autocast the loader can repeat
        problems.append(f"trainer.precision={precision} (the loader repeats {', '.join(PRECISIONS)})")
    if text == "true" and problems:
        raise ValueError("data.volume_in_loader=true, but " + "; ".join(problems))
    if text == "auto" and not _trains_on_cpu(trainer_cfg):
        problems.append("the training runs on an accelerator")
    if problems:
        return None, "feature volumes computed in the model: " + "; ".join(problems)
    return (loader_volume(model, dtype),
            "feature volumes computed in the data loader (the 2D part and the accumulator have no weights)")


def build_datamodule(cfg: DictConfig, model: AtlasModel, log=None) -> AtlasDataModule:
    sample = {
        "num_frames": int(cfg.num_frames),
        "image_size": list(cfg.image_size),
        "voxel_size_m": float(cfg.voxel_size_m),
        "grid_dims": list(cfg.grid_dims),
        "gt_voxel_sizes_m": model.gt_voxel_sizes_m,
    }
    bad = [d for d in sample["grid_dims"] if d % model.input_multiple]
    if bad:
        raise ValueError(f"grid_dims {sample['grid_dims']} must be divisible by {model.input_multiple}")
    data = OmegaConf.to_container(cfg.data, resolve=True)
    trainer_cfg = OmegaConf.to_container(cfg.trainer, resolve=True) if cfg.get("trainer") is not None else {}
    setting = data.get("volume_in_loader", "auto")
    batch_fn, why = resolve_volume_in_loader(setting, model, trainer_cfg)
    num_workers = resolve_num_workers(data.get("num_workers", 0))
    if batch_fn is not None and num_workers and str(setting).lower() == "auto":
        batch_fn.follow_threads(available_cores(), torch.get_num_threads())
        why += (f", in the {'loader process' if num_workers == 1 else 'loader processes'} while torch's threads "
                f"leave a core free (now: {'yes' if batch_fn.active else 'no'})")
    elif batch_fn is not None:
        why += (f", in the {'loader process' if num_workers == 1 else 'loader processes'} beside the step"
                if num_workers else ", in this process as each batch is collated (no loader process)")
    if log is not None:
        log(f"atlas: {num_workers} data loader process(es); {why}")
    return ResumableDataModule(dataset=data["dataset"], sample=sample, batch_size=data.get("batch_size", 1),
                               num_workers=num_workers, samples_per_epoch=data.get("samples_per_epoch"),
                               val_num_frames=data.get("val_num_frames"), seed=int(cfg.seed), batch_fn=batch_fn)


class RunConfig(pl.Callback):
    """Stores the run's resolved config ``cfg`` (a plain dict) in every checkpoint, under :data:`RUN_KEY`."""

    def __init__(self, cfg: Mapping[str, Any]) -> None:
        self.cfg = dict(cfg)

    def on_save_checkpoint(self, trainer: pl.Trainer, pl_module: pl.LightningModule,
                           checkpoint: Dict[str, Any]) -> None:
        checkpoint[RUN_KEY] = self.cfg


class FinalCheckpoint(pl.Callback):
    """Writes ``path`` when training ends, from inside the training processes (so DDP spawn keeps the step)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)

    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        trainer.save_checkpoint(str(self.path))
        if trainer.is_global_zero:
            print(f"atlas: checkpoint written to {self.path}")


class StepCheckpoints(pl.Callback):
    """Keeps ``<dir>/step_XXXXXX.ckpt`` every ``every`` optimizer steps (for learning curves; written atomically)."""

    def __init__(self, directory: Path, every: int) -> None:
        if int(every) < 1:
            raise ValueError(f"checkpoint_every_n_steps must be >= 1, got {every}")
        self.directory = Path(directory)
        self.every = int(every)

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs, batch, batch_idx) -> None:
        step = int(trainer.global_step)
        if step > 0 and step % self.every == 0:
            path = self.directory / f"step_{step:06d}.ckpt"
            if not path.exists():
                trainer.save_checkpoint(str(path))


def resolve_resume(resume: Optional[str], ckpt_dir: Path) -> Optional[str]:
    """The checkpoint to resume from: ``None``; ``"auto"`` (``last.ckpt`` if present); or a path that must exist."""
    if resume in (None, "", False):
        return None
    if str(resume) == "auto":
        last = ckpt_dir / "last.ckpt"
        return str(last) if last.is_file() else None
    path = Path(str(resume))
    if not path.is_file():
        raise FileNotFoundError(f"resume={resume}: checkpoint file not found")
    return str(path)


_EXTERNAL_LAUNCH_VARS = ("LOCAL_RANK", "TORCHELASTIC_RUN_ID", "SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE")


def multirun_safe_strategy(strategy: Any, multirun: bool, env: Optional[Dict[str, str]] = None) -> Tuple[Any, Optional[str]]:
    """The DDP strategy to use inside one job of a Hydra multirun (sweep).

    Lightning's ``ddp`` strategy starts the other ranks by re-running the
    command line; inside a sweep that command line is the whole sweep, so every
    rank would start every job. Unless the processes come from an external
    launcher (torchrun, SLURM, MPI: their environment variables are present),
    ``ddp`` becomes ``ddp_spawn`` (ranks are forked from the job itself).
    Returns the strategy and a note saying what changed (None if nothing).
    """
    env = dict(os.environ if env is None else env)
    external = any(v in env for v in _EXTERNAL_LAUNCH_VARS)
    if multirun and strategy == "ddp" and not external:
        return "ddp_spawn", ("atlas: Hydra multirun with trainer.strategy=ddp would re-run the whole sweep in every "
                             "rank; this job uses ddp_spawn instead (or launch with torchrun / SLURM)")
    return strategy, None


def _hydra_multirun() -> bool:
    try:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        return HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN
    except Exception:  # Hydra absent or not in charge (tests, notebooks)
        return False


def run_training(cfg: DictConfig, callbacks: Optional[Sequence[pl.Callback]] = None) -> str:
    """Train; returns the path of the last checkpoint.

    ``callbacks`` are added to the trainer's own (the ``callbacks`` config group, then the final
    checkpoint, the learning-rate monitor, adaptive threads). ``cfg.resume`` may be a checkpoint path or ``auto``.
    """
    # the model's own transfer hook (which keeps VoxelGrid objects on the host) is the intended one
    warnings.filterwarnings("ignore", message=".*overridden `transfer_batch_to_device`.*")
    threads_setting = cfg.torch_threads
    apply_torch_threads(threads_setting, log=print)
    keep_freed_memory(bool(cfg.malloc_keep))  # fewer page faults per step; loader processes inherit it
    out_dir = Path(cfg.out_dir)
    ckpt_dir = out_dir / "checkpoints"
    ensure_writable_dir(ckpt_dir)  # fail now, not after the first hours of training
    resume = resolve_resume(cfg.resume, ckpt_dir)
    resolve_trainer_precision(cfg)
    pl.seed_everything(int(cfg.seed), workers=True)
    model = AtlasModel(model_config(cfg))
    init = cfg.get("init_weights")
    if init and not resume:  # a resumed run takes its weights (and optimiser state) from the checkpoint instead
        load_initial_weights(model, str(init))
        print(f"atlas: weights from {init} (fine-tuning: a fresh optimiser and schedule)")
    datamodule = build_datamodule(cfg, model, log=print)
    tcfg = OmegaConf.to_container(cfg.trainer, resolve=True)
    tcfg.setdefault("use_distributed_sampler", False)
    if "strategy" in tcfg:
        tcfg["strategy"], note = multirun_safe_strategy(tcfg["strategy"], _hydra_multirun())
        if note:
            warnings.warn(note, RuntimeWarning, stacklevel=2)
    # the callbacks group: one last.ckpt every checkpoint_every_n_steps, overwritten (FinalCheckpoint writes the
    # same file at the end; no last-v1.ckpt), and the non-finite step policy (atlas.training.nonfinite)
    all_callbacks: List[pl.Callback] = build_callbacks(cfg)
    all_callbacks.append(RunConfig(OmegaConf.to_container(cfg, resolve=True)))
    if cfg.keep_checkpoints:  # one file per checkpoint step as well (learning curves)
        all_callbacks.append(StepCheckpoints(ckpt_dir, int(cfg.checkpoint_every_n_steps)))
    last = ckpt_dir / "last.ckpt"
    all_callbacks.append(FinalCheckpoint(last))
    loggers = build_loggers(cfg)
    if loggers:  # Lightning's monitor refuses a trainer without a logger
        all_callbacks.append(pl.callbacks.LearningRateMonitor())
    if threads_setting is None or str(threads_setting).lower() == "auto":
        volume_fn = datamodule.collate.batch_fn  # a LoaderVolume whose volume follows the thread count, or None
        on_change = [volume_fn.threads_changed] if isinstance(volume_fn, LoaderVolume) else []
        all_callbacks.append(AdaptiveThreads(interval_s=float(cfg.threads_interval_s), on_change=on_change))
    all_callbacks.extend(callbacks or [])
    trainer = pl.Trainer(default_root_dir=str(out_dir), logger=loggers or False,
                         callbacks=all_callbacks, plugins=[AtomicCheckpointIO()], **tcfg)
    if resume and trainer.is_global_zero:
        print(f"atlas: resuming from {resume}")
    trainer.fit(model, datamodule=datamodule, ckpt_path=resume)
    return str(last)
