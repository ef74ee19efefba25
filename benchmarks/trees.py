"""Running a script against another commit's code: its git worktree, the environment, the tagged result line.

The benchmarks that compare the current code with a baseline commit (``train_speed.py``,
``seeded_losses.py``) run a small script in a fresh process per version, with ``PYTHONPATH`` at
that version's tree, and read its result from the last stdout line starting with a tag. No torch
import here: the benchmark's own process stays light while the runs train.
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
from typing import Any, Iterator, List, Optional, Sequence

ROOT = Path(__file__).resolve().parent.parent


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
