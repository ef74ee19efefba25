"""Run ``evaluate.py`` in a process of its own and read back the metrics it wrote.

The scripts that score checkpoints (``scripts/record_weights.py``, ``scripts/ship_weights.py``, ``make demo``,
``benchmarks/learning_curve.py``, ``benchmarks/ray_cost_probe.py``, ``benchmarks/semantic_prior.py``) all go
through :func:`run_evaluate`, so that each of them scores exactly what a user's ``python evaluate.py ...`` would
(the same Hydra composition, the same defaults) and reads the same file back.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import IO, Dict, List, Mapping, Optional, Sequence, Tuple, Union

from atlas.runtime.io import DataError

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "evaluate.py"

__all__ = ["run_evaluate", "read_metrics", "scenes_override", "display_command"]


def scenes_override(scenes: Sequence[str]) -> str:
    """``scenes=[a,b,c]``, the Hydra list override."""
    return "scenes=[" + ",".join(str(s) for s in scenes) + "]"


def display_command(overrides: Sequence[str]) -> str:
    """The command as a user types it in the repository root: ``python evaluate.py <overrides>``."""
    return " ".join(["python", "evaluate.py", *[str(o) for o in overrides]])


def read_metrics(out: Union[str, Path], protocol: str = "atlas_fixed") -> Dict[str, object]:
    """``<out>/metrics_<protocol>.json`` parsed (``{"mean": {method: scores}, "per_scene": {...}, ...}``)."""
    path = Path(out) / f"metrics_{protocol}.json"
    if not path.is_file():
        raise DataError(f"{path}: no metrics written (did evaluate.py run with protocol={protocol} and this output?)")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise DataError(f"{path}: not valid JSON ({err})") from None


def run_evaluate(overrides: Sequence[str], out: Union[str, Path], protocol: str = "atlas_fixed",
                 cwd: Optional[Union[str, Path]] = None, stdout: Optional[Union[int, IO]] = None,
                 env: Optional[Mapping[str, str]] = None) -> Tuple[List[str], Dict[str, object]]:
    """``python evaluate.py <overrides> protocol=<protocol>``, then its metrics from ``out``.

    Args:
        overrides: the Hydra overrides (``ckpt=``, ``pred=``, ``data=``, ``scenes=[...]``, ...); ``protocol``
            is appended.
        out: where evaluate.py writes its metrics: its run folder, which is the ``pred=`` folder unless
            ``hydra.run.dir=`` says otherwise.
        cwd: working directory of the process (relative paths in ``overrides`` are read from there).
        stdout: where its output goes (None: this process's; ``subprocess.DEVNULL``; an open file, which
            then takes stderr too).

    Returns:
        ``(command, metrics)``: the overrides as run (``protocol=`` included) and :func:`read_metrics`.

    Raises:
        subprocess.CalledProcessError when evaluate.py fails; :class:`DataError` when it wrote no metrics.
    """
    args = [str(o) for o in overrides] + [f"protocol={protocol}"]
    stderr = subprocess.STDOUT if stdout is not None else None
    subprocess.run([sys.executable, str(SCRIPT), *args], cwd=None if cwd is None else str(cwd), check=True,
                   stdout=stdout, stderr=stderr, env=None if env is None else dict(env))
    return args, read_metrics(out, protocol)
