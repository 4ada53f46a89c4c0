"""Which torch device a run uses: ``cpu`` or ``cuda[:N]``, checked once with a message a user can act on."""

from __future__ import annotations

import torch

from lamarl.errors import ConfigError


def resolve_device(name: str | torch.device) -> torch.device:
    """``name`` as a :class:`torch.device`, refused with one clear line when this machine cannot run it."""
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError) as exc:
        raise ConfigError(f"unknown device {str(name)!r}: use cpu or cuda (cuda:N for the N-th GPU)") from exc
    if device.type == "cpu":
        return device
    if device.type != "cuda":
        raise ConfigError(f"device {str(name)!r} is not supported: use cpu or cuda")
    if not torch.cuda.is_available():
        build = f"torch {torch.__version__}" + ("" if torch.version.cuda else ", a build without CUDA")
        raise ConfigError(f"device {str(name)!r} requested but CUDA is not available ({build})")
    if device.index is not None and device.index >= torch.cuda.device_count():
        raise ConfigError(f"device {str(name)!r} requested but this machine has {torch.cuda.device_count()} GPU(s)")
    return device


def has_native_bf16(device: str | torch.device) -> bool:
    """Whether bf16 matmuls run in hardware on ``device``: a CPU with AVX512-BF16 or AMX, a GPU of compute
    capability 8 or more (or ROCm). Elsewhere they are emulated, and bf16 updates take several times as long as
    fp32 ones (an episode 7x on an AVX2-only EPYC, docs/benchmarks.md). torch's own tests answer "can it run
    bf16", emulated included, so they are not asked."""
    device = torch.device(device)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            return False
        if torch.version.hip:
            return True
        index = device.index if device.index is not None else torch.cuda.current_device()
        return torch.cuda.get_device_properties(index).major >= 8
    try:  # private but long-standing probes of the CPU's features; absent means unknown, taken as no
        return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    except AttributeError:
        return False
