"""Test-wide settings."""

import os

import pytest
import torch

# Small tensors on a 2-core CI machine: one intra-op thread avoids oversubscription (several tests
# spawn env workers); measured 25x slower training steps with 2 threads on a busy 2-core machine.
torch.set_num_threads(1)
os.environ.setdefault("HF_HUB_OFFLINE", "1")  # teachers load from local files only


@pytest.fixture
def kill_bc_in_epoch(monkeypatch):
    """``kill(cfg, epoch)``: run ``train_bc(cfg)`` and stop it with a KeyboardInterrupt as 0-based
    ``epoch`` starts (the checkpoints of the epochs before it stand), then restore the training."""
    from clar_rl.stages.bc import _training

    def kill(cfg, epoch):
        real = _training.train_epoch

        def killed(policy, opt, data, run_cfg, e, device, **kw):
            if e == epoch:
                raise KeyboardInterrupt
            return real(policy, opt, data, run_cfg, e, device, **kw)

        monkeypatch.setattr(_training, "train_epoch", killed)
        try:
            with pytest.raises(KeyboardInterrupt):
                _training.train_bc(cfg)
        finally:
            monkeypatch.setattr(_training, "train_epoch", real)

    return kill
