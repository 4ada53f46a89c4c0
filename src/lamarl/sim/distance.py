"""Distances as the whole simulator measures them: ``sqrt(dx^2 + dy^2)``, the float32 root correctly rounded.

torch's float32 ``sqrt`` on the CPU is not correctly rounded, and how it errs depends on the CPU: its last
bit differs from the correct one for about 1 value in 200 on one development machine and 1 in 5 on
another. A distance compared with a threshold (sensing, occupancy, collisions, neighbours) must be the same
number in every implementation, or a robot at the threshold is decided differently. The compiled loops
(numba) take IEEE roots, which are correctly rounded on every CPU. The torch paths on the CPU take the root
in float64 and round it once to float32, which gives the same number: for a square root, rounding twice from
float64 is exact. CUDA's float32 ``sqrt`` is IEEE's (nvcc's default ``-prec-sqrt=true``), so a GPU takes it
as it is; ``tests/test_device.py`` checks that on the device (``benchmarks/gpu_check.sh`` runs it).
"""

from __future__ import annotations

import torch


def root(squared: torch.Tensor) -> torch.Tensor:
    """The correctly rounded square root of ``squared`` (float32 on the CPU: through float64)."""
    if squared.dtype == torch.float32 and squared.device.type == "cpu":
        return squared.double().sqrt_().float()
    return torch.sqrt(squared)
