"""Running a script against another commit's code: its git worktree, the environment, the tagged result line;
and the recipe's variants that the training benchmarks run.

The benchmarks that compare the current code with a baseline commit (``train_speed.py``,
``seeded_losses.py``) run a small script in a fresh process per version, with ``PYTHONPATH`` at
that version's tree, and read its result from the last stdout line starting with a tag. No torch
import here: the benchmark's own process stays light while the runs train (which is also why
:data:`RECIPE_VARIANTS` lives here rather than in ``common.py``, which imports torch).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Sequence

ROOT = Path(__file__).resolve().parent.parent

#: the variants of ``experiment=synthetic_cpu`` that ``train_speed.py``, ``train_step_parts.py`` and
#: ``seeded_losses.py`` run: name -> Hydra overrides, the same for the current code and a baseline commit
RECIPE_VARIANTS: Dict[str, List[str]] = {
    "recipe": [],
    "recipe_fp32": ["trainer.precision=32"],
    "img320_var": ["image_size=[320,240]"],
    "frames50": ["num_frames=50"],
    "light_fpn": ["backbone=light_fpn", "accumulator=mean"],  # the learned 2D CNN and the plain mean
    "plain_layout": ["decoder.channels_last=false"],  # without the channels-last 3D CNN
    "recipe_passive": ["omp_wait_policy=passive"],  # OpenMP threads that sleep at once instead of spinning briefly
    "recipe_one_worker": ["data.num_workers=1"],  # one loader process (auto: none on <= 2 cores)
    "recipe_one_thread": ["torch_threads=1"],  # one torch thread
}


def variant_overrides(names: Sequence[str]) -> Dict[str, List[str]]:
    """``{name: overrides}`` of :data:`RECIPE_VARIANTS` for ``names``; SystemExit naming the known ones otherwise."""
    unknown = [n for n in names if n not in RECIPE_VARIANTS]
    if unknown:
        raise SystemExit(f"unknown variant(s) {unknown}; known: {', '.join(RECIPE_VARIANTS)}")
    return {n: list(RECIPE_VARIANTS[n]) for n in names}


@contextmanager
def baseline_worktree(commit: str) -> Iterator[Path]:
    """The code of ``commit`` checked out (detached) into a temporary git worktree, removed on exit."""
    tree = Path(tempfile.mkdtemp(prefix="atlas_baseline_")) / "tree"
    subprocess.run(["git", "worktree", "add", "--detach", str(tree), str(commit)], cwd=str(ROOT), check=True,
                   capture_output=True)
    try:
        yield tree
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=str(ROOT), capture_output=True)
        try:
            tree.parent.rmdir()  # the temporary folder the worktree lived in
        except OSError:
            pass


class Neighbour:
    """A process that keeps one core busy (a plain Python loop) while in the ``with`` block.

    It is this process's child, so a run started beside it (a sibling) counts it as another process.
    """

    def __enter__(self) -> "Neighbour":
        self.proc = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        time.sleep(0.5)
        return self

    def __exit__(self, *exc) -> None:
        self.proc.kill()
        self.proc.wait()


def tree_env(root: Path, **extra: str) -> dict:
    """This process's environment for a run of the code in ``root``: its ``PYTHONPATH``, and no OpenMP
    settings inherited (each version chooses its own), plus ``extra``."""
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "OMP_NUM_THREADS")}
    env["PYTHONPATH"] = str(root)
    env.update(extra)
    return env


def tagged_result(text: str, tag: str, returncode: Optional[int], log: Path, label: str) -> Any:
    """The JSON after ``tag + " "`` on the last such line of a run's output ``text``; the output goes to ``log``
    under ``label``. RuntimeError (pointing at the log) when the run failed or printed no such line."""
    with open(log, "a") as f:
        f.write(f"\n### {label}\n{text[-6000:]}\n")
    lines = [ln for ln in text.splitlines() if ln.startswith(tag + " ")]
    if returncode != 0 or not lines:
        raise RuntimeError(f"run failed ({label}); see {log}")
    return json.loads(lines[-1][len(tag) + 1:])


def run_tagged(root: Path, runner: str, args: Sequence[Any], tag: str, log: Path, label: str) -> Any:
    """``python -c runner *args`` in ``root`` with :func:`tree_env`; its :func:`tagged_result`."""
    argv: List[str] = [sys.executable, "-c", runner, *(str(a) for a in args)]
    out = subprocess.run(argv, cwd=str(root), env=tree_env(root), capture_output=True, text=True)
    return tagged_result(out.stdout + "\n" + out.stderr, tag, out.returncode, log, label)
