"""Fixtures shared by the test tree."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from ehcama.config import TrainConfig
from ehcama.train import Trainer


@pytest.fixture(autouse=True)
def _restore_torch_threads():
    """Each test starts with the process's thread count: a test (or a run with ``threads`` set)
    that changes it must not change the numerics of the tests after it."""
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


class Interrupted(Exception):
    """Stands for a process killed right after a checkpoint was written."""


@pytest.fixture
def interrupt_after_checkpoint() -> Callable[[TrainConfig, Path, int], Trainer]:
    """Train ``cfg`` into ``run_dir`` and stop right after its ``n``-th checkpoint."""

    def run(cfg: TrainConfig, run_dir: Path, n: int) -> Trainer:
        trainer = Trainer(cfg, run_dir, progress=False)
        original = trainer.checkpoint
        written = []

        def checkpoint_then_stop() -> None:
            original()
            written.append(1)
            if len(written) == n:
                raise Interrupted

        trainer.checkpoint = checkpoint_then_stop  # type: ignore[method-assign]
        with pytest.raises(Interrupted):
            trainer.train()
        return trainer

    return run
