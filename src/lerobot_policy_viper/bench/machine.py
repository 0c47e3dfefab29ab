"""Which machine a figure was measured on: CPU model, the vector instruction sets that decide
PyTorch's CPU kernels, cores, torch, GPU.

This project's machine changes its CPU model from day to day (an Intel Xeon with AMX one day, an
AMD EPYC with AVX2 only another), and the same training step costs very different times on the
two, so every result records `machine_info()` and a comparison puts side by side only results
whose `cpu_key` agrees.
"""

import functools
import os
import platform
import subprocess

# The instruction sets that select oneDNN's and PyTorch's CPU kernels, in /proc/cpuinfo's names.
ISA_FLAGS = ("avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile", "amx_bf16", "amx_int8")


def _cpuinfo() -> dict[str, str]:
    """The first processor's fields of /proc/cpuinfo ({} where there is none)."""
    try:
        text = open("/proc/cpuinfo").read()
    except OSError:
        return {}
    fields = {}
    for line in text.split("\n\n")[0].splitlines():
        key, sep, value = line.partition(":")
        if sep:
            fields[key.strip()] = value.strip()
    return fields


def _lscpu_model() -> str | None:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    for line in out.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "Model name":
            return value.strip()
    return None


@functools.cache
def machine_info() -> dict:
    """This machine: {"cpu_model", "cpu_family", "isa", "cores", "arch", "torch", "gpu"}, where
    `isa` lists the flags of `ISA_FLAGS` the CPU has (e.g. ["avx2", "fma"] on an AMD EPYC of
    family 23, with "avx512f", ..., "amx_tile" on a Sapphire Rapids Xeon)."""
    import torch

    info = _cpuinfo()
    flags = set(info.get("flags", "").split())
    family = "/".join(info[k] for k in ("cpu family", "model") if k in info) or None
    return {"cpu_model": _lscpu_model() or info.get("model name") or platform.processor() or "unknown",
            "cpu_family": family, "isa": [f for f in ISA_FLAGS if f in flags], "cores": os.cpu_count(),
            "arch": platform.machine(), "torch": torch.__version__,
            "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}


def cpu_key(info: dict) -> str:
    """What a side-by-side comparison must share: the CPU model, its family/model numbers and
    vector instruction sets (the same name string has covered different parts on some clouds)."""
    return f"{info['cpu_model']} [{info.get('cpu_family') or '?'}] {'+'.join(info.get('isa') or []) or 'no AVX2'}"


def machine() -> str:
    """One line for a results file: "AMD EPYC [23/49] avx2+fma, 2 cores, x86_64, torch 2.11.0, no GPU"."""
    info = machine_info()
    return f"{cpu_key(info)}, {info['cores']} cores, {info['arch']}, torch {info['torch']}, {info['gpu'] or 'no GPU'}"
