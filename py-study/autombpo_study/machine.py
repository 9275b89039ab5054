"""The machine each result of the study was made on. An evaluation's returns are the same bits
on one machine whatever the slots and order, but not on another CPU (docs/study/protocol-1/RUNS.md):
libtorch and MKL pick their kernels by the instructions the CPU has, and a last-bit difference
early in a run grows into another run within an epoch. So every unit's record names the id of the
machine that ran it, described in docs/study/machines/ID.json.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
from importlib import metadata
from pathlib import Path

# The instruction sets that the numeric libraries here dispatch on.
ISA_FLAGS = (
    "sse4_1", "sse4_2", "avx", "avx2", "fma", "f16c", "avx_vnni", "avx512f", "avx512dq", "avx512cd",
    "avx512bw", "avx512vl", "avx512_vnni", "avx512_bf16", "avx512_fp16", "avx512ifma", "avx512vbmi",
    "avx512_vbmi2", "avx512_bitalg", "avx512_vpopcntdq", "amx_tile", "amx_bf16", "amx_int8",
)
PACKAGES = ("torch", "numpy", "gymnasium", "mujoco", "pybullet")


def cpuinfo(text: str) -> dict:
    """The first processor's vendor, family, model, name and dispatch-relevant flags."""
    fields: dict[str, str] = {}
    for line in text.splitlines():
        if not line.strip():
            break
        key, _, value = line.partition(":")
        fields[key.strip()] = value.strip()
    flags = set(fields.get("flags", "").split())
    return {
        "vendor": fields.get("vendor_id", "unknown"),
        "family": fields.get("cpu family", "unknown"),
        "model": fields.get("model", "unknown"),
        "model_name": fields.get("model name", "unknown"),
        "isa": [f for f in ISA_FLAGS if f in flags],
    }


def describe_machine() -> dict:
    cpu_path = Path("/proc/cpuinfo")
    cpu = cpuinfo(cpu_path.read_text()) if cpu_path.exists() else {"model_name": platform.processor()}
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    try:
        import torch

        capability = torch.backends.cpu.get_cpu_capability()
    except ImportError:
        capability = None
    return {
        "cpu": cpu,
        "torch_cpu_capability": capability,
        "libc": " ".join(platform.libc_ver()),
        "machine": platform.machine(),
        "packages": versions,
    }


def machine_id(description: dict) -> str:
    return hashlib.sha256(json.dumps(description, sort_keys=True).encode()).hexdigest()[:12]


def machine(folder: Path, description: dict | None = None) -> str:
    """This machine's id; its description is written to FOLDER/ID.json when new."""
    description = description or describe_machine()
    ident = machine_id(description)
    path = folder / f"{ident}.json"
    if not path.exists():
        folder.mkdir(parents=True, exist_ok=True)
        # Renamed into place: units on several nodes may describe the same machine type at once.
        tmp = folder / f".{ident}.{os.getpid()}.tmp"
        tmp.write_text(json.dumps(description, indent=1, sort_keys=True) + "\n")
        tmp.replace(path)
    return ident


def made_on(docs: Path, unit: str) -> str | None:
    """The machine that made UNIT's committed result (its record's last), if recorded."""
    record = docs / "units" / f"{unit}.json"
    machines = json.loads(record.read_text())["machines"] if record.exists() else []
    return machines[-1] if machines else None
