"""The torch device an agent trains on, checked before anything is written."""
from __future__ import annotations

import torch

from envs.errors import InputError


def check_device(device: str) -> str:
    """`device` if this torch can train on it (cpu, cuda, cuda:N); InputError otherwise.

    SB3 falls back to the CPU for an unavailable CUDA, and the run record would then say cuda.
    """
    try:
        parsed = torch.device(device)
    except (RuntimeError, TypeError):
        parsed = None
    if parsed is None or parsed.type not in ("cpu", "cuda"):
        raise InputError(f"device = {device!r} is not allowed; use cpu, cuda or cuda:N")
    if parsed.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device = {device!r}: this torch has no usable CUDA device; use cpu")
    if parsed.type == "cuda" and parsed.index is not None and parsed.index >= torch.cuda.device_count():
        raise InputError(f"device = {device!r}: there are {torch.cuda.device_count()} CUDA devices")
    return device
