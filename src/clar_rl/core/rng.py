"""The process's global random generators (torch, numpy's legacy RNG, Python's ``random``): seed
them, capture them into a checkpoint, restore them on resume."""

from __future__ import annotations

import random
import warnings
from typing import Any, Mapping

import numpy as np
import torch

__all__ = ["capture_rng_state", "restore_rng_state", "seed_everything"]


def seed_everything(seed: int) -> None:
    """Seed torch (CPU and CUDA), numpy's global RNG and Python's ``random``."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def capture_rng_state() -> dict[str, Any]:
    """Global RNG states of this process: torch CPU, every CUDA device (only when CUDA is already
    initialised: querying it would create a context), numpy's legacy RNG and Python's ``random``."""
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: Mapping[str, Any]) -> None:
    """Inverse of :func:`capture_rng_state`. CUDA states are restored only when the device count
    matches (a checkpoint moved to another machine still loads, with a warning)."""
    if "torch" in state:
        torch.set_rng_state(torch.as_tensor(state["torch"], dtype=torch.uint8).cpu())
    if "numpy" in state:
        np.random.set_state(tuple(state["numpy"]))
    if "python" in state:
        py = state["python"]
        random.setstate((py[0], tuple(py[1]), py[2]))
    if "cuda" in state and torch.cuda.is_available():
        cuda_states = list(state["cuda"])
        if len(cuda_states) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all([torch.as_tensor(s, dtype=torch.uint8).cpu() for s in cuda_states])
        else:
            warnings.warn(
                f"checkpoint holds {len(cuda_states)} CUDA RNG states but {torch.cuda.device_count()} devices "
                "are visible: CUDA RNG not restored",
                stacklevel=2,
            )
