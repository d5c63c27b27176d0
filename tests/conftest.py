"""Fixtures shared by the test tree."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from ehcama.config import TrainConfig
from ehcama.train import Trainer

# The suite runs on pytest-xdist workers (pyproject: ``-n auto``). Each worker gets an equal share
# of the cores as torch intra-op threads, and so do the subprocesses its tests start (through
# OMP_NUM_THREADS, which torch reads at import), so that workers do not oversubscribe the
# machine and a test that compares a subprocess's run with one in the worker compares runs made
# with the same thread count (RL training is chaotic: another thread count rounds differently).
if "PYTEST_XDIST_WORKER_COUNT" in os.environ:
    _cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)  # as xdist counts
    _share = max(1, _cores // int(os.environ["PYTEST_XDIST_WORKER_COUNT"]))
    os.environ["OMP_NUM_THREADS"] = str(_share)
    torch.set_num_threads(_share)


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
def interrupt_after_checkpoint() -> Callable[..., Trainer]:
    """Train ``cfg`` into ``run_dir`` (``resume=True``: continue it) and stop right after its
    ``n``-th checkpoint."""

    def run(cfg: TrainConfig, run_dir: Path, n: int, resume: bool = False) -> Trainer:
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
            trainer.train(resume=resume)
        return trainer

    return run
