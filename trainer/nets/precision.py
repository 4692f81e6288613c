"""Which arithmetic a training step uses: bfloat16 only where the hardware does it natively.

A bfloat16 autocast pays on a CUDA GPU that has bfloat16 units and on a CPU with AMX or
AVX512-BF16. On a CPU without them, PyTorch emulates it, many times slower than float32
(benchmarks/trainer_bench.py measures both, benchmarks/README.md says on which machines),
and its slow kernels also round differently. So ``auto``
asks the hardware once per process, logs what it found and picks bfloat16 only where it is
native; an explicit ``bfloat16`` where it is not is honoured with a warning that gives the
cost measured on this machine.

``HINTED_BFLOAT16_NATIVE=0`` (or ``1``) overrides the check, for a machine it misjudges;
the tests set it to 0 so that every CPU runs them alike.
"""

from __future__ import annotations

import functools
import logging
import os
import time
from pathlib import Path

import torch

from trainer.settings import Precision

log = logging.getLogger("hinted.precision")
OVERRIDE = "HINTED_BFLOAT16_NATIVE"


def _cpu_flags() -> set[str]:
    """The CPU's feature flags from /proc/cpuinfo (empty where there is none)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    for line in text.splitlines():
        if line.startswith(("flags", "Features")):
            return set(line.partition(":")[2].split())
    return set()


def _cpu_native() -> tuple[bool, str]:
    """Whether this CPU has bfloat16 units, and which (PyTorch's own check, else cpuinfo)."""
    cpu = getattr(torch, "cpu", None)
    amx = getattr(cpu, "_is_amx_tile_supported", None)
    avx = getattr(cpu, "_is_avx512_bf16_supported", None)
    if amx is not None and avx is not None:
        has_amx, has_avx = bool(amx()), bool(avx())
    else:  # an older PyTorch: the kernel's flags say the same
        flags = _cpu_flags()
        has_amx, has_avx = "amx_bf16" in flags, "avx512_bf16" in flags
    if has_amx:
        return True, "this CPU has AMX"
    if has_avx:
        return True, "this CPU has AVX512-BF16"
    return False, "this CPU has neither AMX nor AVX512-BF16"


@functools.cache
def native_bfloat16(device_type: str) -> tuple[bool, str]:
    """(native, why) for ``device_type`` ("cpu" or "cuda"); asked once per process."""
    override = os.environ.get(OVERRIDE, "").strip()
    if override in {"0", "1"}:
        return override == "1", f"{OVERRIDE}={override}"
    if device_type == "cuda":
        try:
            ok = torch.cuda.is_bf16_supported(including_emulation=False)
        except TypeError:  # an older PyTorch without the argument
            ok = torch.cuda.is_bf16_supported()
        name = torch.cuda.get_device_name()
        return ok, f"{name} {'has' if ok else 'lacks'} bfloat16 units"
    if device_type == "cpu":
        return _cpu_native()
    return False, f"no bfloat16 check for a {device_type} device"


def bfloat16_cost(device_type: str = "cpu", reps: int = 3) -> tuple[float, float]:
    """How many times longer a small convolution's and a matrix product's forward and
    backward passes take under a bfloat16 autocast than in float32, measured here (a
    fraction of a second): (convolution, matrix product)."""
    gen = torch.Generator().manual_seed(0)
    image = torch.randn(8, 32, 32, 32, generator=gen).to(device_type)
    rows = torch.randn(256, 512, generator=gen).to(device_type)
    conv = torch.nn.Conv2d(32, 32, 3, padding=1).to(device_type)
    linear = torch.nn.Linear(512, 512).to(device_type)

    def best(layer: torch.nn.Module, x: torch.Tensor, bf16: bool) -> float:
        fastest = float("inf")
        for _ in range(reps + 1):  # the first is a warm-up
            t = time.perf_counter()
            with torch.autocast(device_type, dtype=torch.bfloat16, enabled=bf16):
                layer(x).float().sum().backward()
            if device_type == "cuda":
                torch.cuda.synchronize()
            fastest = min(fastest, time.perf_counter() - t)
        return fastest

    return tuple(  # type: ignore[return-value]
        best(layer, x, True) / max(best(layer, x, False), 1e-9)
        for layer, x in ((conv, image), (linear, rows))
    )


def use_bfloat16(precision: Precision, device: torch.device) -> bool:
    """Whether a step with ``precision`` on ``device`` runs under a bfloat16 autocast; logs
    what ``auto`` found, and warns with the measured cost where bfloat16 is asked for on
    hardware that only emulates it."""
    if precision == "float32":
        return False
    native, why = native_bfloat16(device.type)
    if precision == "auto":
        log.info("precision auto: %s (%s)", "bfloat16 autocast" if native else "float32", why)
        return native
    if not native:
        conv, matmul = bfloat16_cost(device.type)
        log.warning(
            "precision bfloat16 on a %s where it is emulated (%s): measured here, a bfloat16 "
            "convolution takes %.1fx and a matrix product %.1fx as long as in float32; use "
            "--precision auto (float32 here) unless comparing the two",
            device.type,
            why,
            conv,
            matmul,
        )
    return True
