"""The thread policy: OpenMP wait policy before torch loads, thread count from the cores others leave free."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from atlas.runtime.threads import (CpuSampler, _read_cpu_busy, available_cores, choose_threads, prepare_openmp,
                                   resolve_num_workers, resolve_threads)

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _fresh_python(code: str, env_extra=None) -> str:
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    env.update(env_extra or {})
    env["PYTHONPATH"] = ROOT
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_prepare_openmp_default_override_and_user_env():
    code = """
        import os, sys
        from atlas.runtime.threads import prepare_openmp
        print(prepare_openmp(sys.argv[1:] + {argv!r}), os.environ.get("OMP_WAIT_POLICY", "unset"))
    """
    assert _fresh_python(code.format(argv=[])) == "auto unset"  # OpenMP's own default
    assert _fresh_python(code.format(argv=["seed=1", "omp_wait_policy=active"])) == "active ACTIVE"
    assert _fresh_python(code.format(argv=["omp_wait_policy=passive"])) == "passive PASSIVE"
    # the environment variable is the user's explicit choice and wins over everything
    assert _fresh_python(code.format(argv=["omp_wait_policy=passive"]), {"OMP_WAIT_POLICY": "active"}) == "active active"


def test_prepare_openmp_rejects_unknown_policy_and_is_too_late_after_torch():
    with pytest.raises(ValueError, match="omp_wait_policy"):
        prepare_openmp(["omp_wait_policy=sometimes"])
    code = """
        import os
        import torch
        from atlas.runtime.threads import prepare_openmp
        print(prepare_openmp(["omp_wait_policy=passive"]), "OMP_WAIT_POLICY" in os.environ)
    """
    assert _fresh_python(code) == "auto False"  # nothing set that could no longer act


def test_choose_threads_leaves_the_cores_others_use():
    assert choose_threads(2, 0.0) == 2
    assert choose_threads(2, 0.4) == 2  # less than half a core busy: keep it
    assert choose_threads(2, 0.6) == 1
    assert choose_threads(2, 1.0) == 1
    assert choose_threads(2, 5.0) == 1  # never below one
    assert choose_threads(16, 3.2) == 13
    assert choose_threads(1, 0.0) == 1


def test_resolve_threads_user_value_and_errors():
    assert resolve_threads(3)[0] == 3
    assert resolve_threads("2")[0] == 2
    n, reason = resolve_threads("auto", sample_s=0.05)
    assert 1 <= n <= available_cores() and "auto" in reason
    for bad in (0, -1, "many"):
        with pytest.raises(ValueError, match="torch_threads"):
            resolve_threads(bad)


def test_resolve_num_workers_auto_by_cores_user_value_and_errors():
    # torch on every core: none on <= 2 cores; 1 on 3-4, 2 beyond
    assert [resolve_num_workers("auto", cores=c, threads=c) for c in (1, 2, 3, 4, 5, 64)] == [0, 0, 1, 1, 2, 2]
    assert resolve_num_workers(None, cores=2, threads=2) == 0
    assert resolve_num_workers("auto", cores=2, threads=1) == 1  # a busy neighbour has the other core
    assert resolve_num_workers("AUTO") == resolve_num_workers("auto", cores=available_cores())
    assert resolve_num_workers(3, cores=2) == 3 and resolve_num_workers("0") == 0
    for bad in (-1, "two", 1.5j):
        with pytest.raises(ValueError, match="num_workers"):
            resolve_num_workers(bad)


def test_build_datamodule_resolves_auto_workers(tmp_path, monkeypatch):
    """The data configs' ``num_workers: auto`` reaches the loaders as the count for this machine."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    import atlas.runtime.threads as threads
    from atlas.model.module import AtlasModel
    from atlas.training.run import build_datamodule

    with initialize_config_dir(config_dir=os.path.join(ROOT, "conf"), version_base="1.3"):
        cfg = compose("train", overrides=["experiment=synthetic_cpu", f"paths.data_dir={tmp_path}", f"out_dir={tmp_path}"])
    assert cfg.data.num_workers == "auto"
    model = AtlasModel(OmegaConf.to_container(cfg, resolve=True))
    import torch

    before = torch.get_num_threads()
    try:
        for cores, torch_threads, expected in ((2, 2, 0), (2, 1, 1), (8, 8, 2)):
            monkeypatch.setattr(threads, "available_cores", lambda c=cores: c)
            torch.set_num_threads(torch_threads)
            assert build_datamodule(cfg, model).num_workers == expected
    finally:
        torch.set_num_threads(before)


def test_read_cpu_busy_parses_proc_stat(tmp_path):
    stat = tmp_path / "stat"
    # user nice system idle iowait irq softirq steal (ticks)
    stat.write_text("cpu  999 0 0 0 0 0 0 0 0 0\n"
                    "cpu0 100 5 20 1000 50 1 2 0 0 0\n"
                    "cpu1 300 0 40 500 10 0 0 0 0 0\n"
                    "intr 12345\n")
    tick = os.sysconf("SC_CLK_TCK")
    assert _read_cpu_busy({0}, stat, count_nice=True) == pytest.approx((100 + 5 + 20 + 1 + 2) / tick)
    assert _read_cpu_busy({0}, stat) == pytest.approx((100 + 20 + 1 + 2) / tick)  # niced time gives way
    assert _read_cpu_busy({0, 1}, stat) == pytest.approx((123 + 340) / tick)
    assert _read_cpu_busy({7}, stat) is None


_SPIN = "import time\nt = time.time()\nwhile time.time() - t < 30: pass\n"


@pytest.mark.skipif(not os.path.exists("/proc/stat"), reason="needs /proc")
def test_sampler_sees_a_neighbour_but_not_its_own_children():
    sampler = CpuSampler()
    time.sleep(0.5)
    if sampler.others_busy() > 0.3 or available_cores() < 2:
        pytest.skip("needs a quiet machine with 2 or more cores: other processes are busy, so a neighbour "
                    "cannot be told apart")
    # a spinning process that is not ours (the shell that starts it exits, so it is re-parented)
    pid = int(subprocess.run(["sh", "-c", f"{sys.executable} -c '{_SPIN}' >/dev/null 2>&1 & echo $!"],
                             capture_output=True, text=True, check=True).stdout.split()[0])
    try:
        time.sleep(0.3)
        sampler = CpuSampler()
        time.sleep(1.0)
        with_neighbour = sampler.others_busy()
    finally:
        os.kill(pid, signal.SIGKILL)
    child = subprocess.Popen([sys.executable, "-c", _SPIN])  # our child: a data-loader worker, say
    try:
        time.sleep(0.3)
        sampler = CpuSampler()
        time.sleep(1.0)
        with_child = sampler.others_busy()
    finally:
        child.kill()
        child.wait()
    assert with_neighbour >= 0.6, with_neighbour
    assert with_child <= with_neighbour - 0.5, (with_child, with_neighbour)


def test_adaptive_threads_callback_follows_the_load(monkeypatch):
    import torch

    from atlas.runtime import adaptive

    monkeypatch.setattr(adaptive, "available_cores", lambda: 4)
    lines = []
    calls = []
    cb = adaptive.AdaptiveThreads(interval_s=0.0, log=lines.append, on_change=[calls.append])
    loads = iter([2.0, 2.0, 0.0])

    class FakeSampler:
        def others_busy(self):
            return next(loads)

    class FakeTrainer:
        global_step = 7

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)  # a known start, whatever the environment set
        cb.on_train_start(FakeTrainer(), None)
        cb._sampler = FakeSampler()
        cb.on_train_batch_end(FakeTrainer(), None, None, None, 0)
        assert torch.get_num_threads() == 2 and cb.changes == [(7, 2)]
        cb.on_train_batch_end(FakeTrainer(), None, None, None, 1)  # same load: no change, no log line
        assert cb.changes == [(7, 2)] and len(lines) == 1 and "threads -> 2 of 4" in lines[0]
        cb.on_train_batch_end(FakeTrainer(), None, None, None, 2)  # the neighbour left
        assert torch.get_num_threads() == 4 and cb.changes[-1] == (7, 4)
        assert calls == [2, 4]  # on_change hears every change, once
    finally:
        torch.set_num_threads(before)


def test_twenty_seeded_steps_agree_whatever_the_thread_count(tmp_path):
    """The thread policy changes how work is split, not what is computed: 20 seeded Adam steps of the CPU
    recipe's network (colour + variance) at 1 and 2 threads.

    In float32 the losses are the same (measured on an AMD EPYC: equal to the last bit).
    Under bf16 autocast oneDNN's kernels split their reductions by thread, and the rounding difference grows
    over Adam steps at a rate that depends on the data, the CPU and which layers round to bf16 (measured on
    an AMD EPYC: 0 for 3 steps, then up to 3e-2). So the bf16 runs must agree before Adam amplifies anything
    (the first 3 steps) and then stay as close to each other as bf16 keeps to float32 anyway (up to 8e-2
    here): the thread count adds nothing beyond the precision's own rounding. docs/performance.md measures
    the recipe's drift."""
    import torch

    from atlas.plugins.testing import build_model, tiny_batch, tiny_scene, train_losses

    scene = tiny_scene(tmp_path)

    def run(threads, bf16):
        before = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            model = build_model(["backbone=colour", "accumulator=mean_variance", "heads.tsdf.band_weight=1",
                                 "decoder.channels_last=false"], seed=3).train()
            batch = tiny_batch(model, scene, num_frames=6)
            return train_losses(model, batch, torch.optim.Adam(model.parameters(), lr=1e-3), 20, bf16=bf16)
        finally:
            torch.set_num_threads(before)

    def rel(a, b):
        return [abs(x - y) / max(abs(x), 1e-12) for x, y in zip(a, b)]

    f_one, f_two = run(1, False), run(2, False)
    assert max(rel(f_one, f_two)) < 1e-6, [round(r, 7) for r in rel(f_one, f_two)]
    assert f_one[-1] < f_one[0]  # and it learns
    one, two = run(1, True), run(2, True)
    drift = rel(one, two)
    precision = max(rel(f_one, one) + rel(f_two, two))  # what bf16 does to the float32 trajectory
    assert max(drift[:3]) < 1e-4 and max(drift) <= max(precision, 1e-3), (
        [round(r, 5) for r in drift], round(precision, 5))
