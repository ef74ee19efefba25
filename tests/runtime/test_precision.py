"""``precision=auto``: bf16 only where the machine runs it natively, decided from the flags once, said once."""

import warnings

import pytest
import torch
from omegaconf import OmegaConf

from atlas.runtime import precision as prec
from atlas.runtime.precision import autocast_dtype, cpu_bf16_support, precision_name, resolve_precision

NATIVE = dict(flags={"avx2", "avx512f", "avx512_bf16"}, capability="AVX512", onednn_isa="", mkldnn_bf16=True)


def test_a_cpu_with_avx512_bf16_runs_bf16_natively():
    native, why = cpu_bf16_support(**NATIVE)
    assert native and "avx512_bf16" in why
    assert cpu_bf16_support(**dict(NATIVE, flags={"avx2", "amx_bf16"}))[0]
    assert cpu_bf16_support(**dict(NATIVE, onednn_isa="AVX512_CORE_AMX"))[0]


@pytest.mark.parametrize("change,words", [
    (dict(flags={"avx2", "fma"}), "no native bf16: AVX2"),
    (dict(flags={"avx2", "avx512f"}), "no native bf16: AVX-512"),
    (dict(mkldnn_bf16=False), "oneDNN"),
    (dict(capability="AVX2"), "ATEN_CPU_CAPABILITY"),
    (dict(onednn_isa="AVX2"), "ONEDNN_MAX_CPU_ISA"),
    (dict(onednn_isa="avx512_core"), "ONEDNN_MAX_CPU_ISA"),
])
def test_no_native_bf16_without_the_instructions_or_under_the_avx2_emulation(change, words):
    native, why = cpu_bf16_support(**dict(NATIVE, **change))
    assert not native and words in why


@pytest.fixture
def machine(monkeypatch):
    """Pretend this machine does or does not run bf16 natively."""
    def set_native(native: bool):
        monkeypatch.setattr(prec, "native_bf16", lambda device_type="cpu": (native, "pretended"))
        monkeypatch.setattr(prec, "_SAID", set())
    return set_native


def test_auto_picks_fp32_without_native_bf16_and_says_so_once(machine):
    machine(False)
    lines = []
    assert resolve_precision("auto", log=lines.append) == "32"
    assert resolve_precision("AUTO", lightning=True, log=lines.append) == "32-true"
    assert autocast_dtype("auto") is None
    assert lines == ["atlas: precision=auto: fp32 (pretended)"]


def test_auto_picks_bf16_with_native_bf16(machine):
    machine(True)
    lines = []
    assert resolve_precision("auto", log=lines.append) == "bf16"
    assert resolve_precision("auto", lightning=True, log=lines.append) == "bf16-mixed"
    assert autocast_dtype("auto") is torch.bfloat16
    assert lines == ["atlas: precision=auto: bf16 (pretended)"]


def test_an_explicit_bf16_without_native_bf16_runs_with_a_warning(machine):
    machine(False)
    with pytest.warns(RuntimeWarning, match=r"about 250x slower.*precision=auto picks fp32"):
        assert autocast_dtype("bf16-mixed") is torch.bfloat16
    machine(True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert autocast_dtype("bf16") is torch.bfloat16
        assert autocast_dtype("32") is None


def test_the_decision_is_cached_per_device_type():
    prec._native_bf16_cached.cache_clear()
    first = prec.native_bf16("cpu")
    assert prec.native_bf16("cpu") is first  # the same object: decided once
    assert prec._native_bf16_cached.cache_info().misses == 1


def test_this_machine_agrees_with_torchs_own_check():
    """On this machine, native bf16 implies torch's oneDNN check (the converse needs the flags too)."""
    native, why = prec.native_bf16("cpu")
    assert not native or torch.ops.mkldnn._is_mkldnn_bf16_supported(), why


def test_precision_names():
    assert [precision_name(d) for d in (torch.bfloat16, torch.float16, None)] == ["bf16", "16", "32"]


def test_training_records_the_precision_it_decided(machine):
    from atlas.training.run import resolve_trainer_precision

    machine(False)
    cfg = OmegaConf.create({"trainer": {"accelerator": "cpu", "precision": "auto"}})
    assert resolve_trainer_precision(cfg, log=None) == "32-true" and cfg.trainer.precision == "32-true"
    machine(True)
    cfg = OmegaConf.create({"trainer": {"accelerator": "cpu", "precision": "auto"}})
    assert resolve_trainer_precision(cfg, log=None) == "bf16-mixed"
    explicit = OmegaConf.create({"trainer": {"accelerator": "cpu", "precision": "16-mixed"}})
    assert resolve_trainer_precision(explicit, log=None) == "16-mixed"


def test_every_command_defaults_to_auto():
    from pathlib import Path

    conf = Path(__file__).resolve().parents[2] / "conf"
    assert OmegaConf.load(conf / "trainer" / "cpu.yaml").precision == "auto"
    assert OmegaConf.load(conf / "reconstruct.yaml").precision == "auto"
    assert OmegaConf.load(conf / "tools" / "evaluate.yaml").reconstruct.precision == "auto"
