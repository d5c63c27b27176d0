"""Fault injection for the subprocesses of tests/test_faults.py (drivers, Ray workers).

Put on ``PYTHONPATH`` with ``EHCAMA_FAULTS=DIR`` set, it wraps ``Trainer.checkpoint`` once
``ehcama.train`` is imported. After a checkpoint in the middle of a run of trial KEY:

- ``DIR/kill-KEY`` exists: the process SIGKILLs itself (once: it leaves ``DIR/killed-KEY``
  holding its pid, and a retry of the trial is not killed again);
- ``DIR/pause`` exists and ``DIR/go`` does not: it writes its pid to ``DIR/paused-KEY`` and
  waits (at most 120 s) for ``DIR/go``, so that a test can kill it or its node at a known point.
"""

import importlib.abc
import importlib.util
import os
import signal
import sys
import time
from pathlib import Path


def _patch(module):
    control = Path(os.environ["EHCAMA_FAULTS"])
    original = module.Trainer.checkpoint

    def checkpoint(self):
        original(self)
        if self.episodes >= self.cfg.episodes:
            return  # the last one: the run is over
        key = self.run_dir.parent.name
        if (control / f"kill-{key}").exists() and not (control / f"killed-{key}").exists():
            (control / f"killed-{key}").write_text(str(os.getpid()))
            os.kill(os.getpid(), signal.SIGKILL)
        if (control / "pause").exists() and not (control / "go").exists():
            (control / f"paused-{key}").write_text(str(os.getpid()))
            deadline = time.monotonic() + 120
            while not (control / "go").exists() and time.monotonic() < deadline:
                time.sleep(0.05)

    module.Trainer.checkpoint = checkpoint


class _PatchOnImport(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name != "ehcama.train":
            return None
        sys.meta_path.remove(self)
        spec = importlib.util.find_spec(name)
        run = spec.loader.exec_module

        def exec_module(module):
            run(module)
            _patch(module)

        spec.loader.exec_module = exec_module
        return spec


if os.environ.get("EHCAMA_FAULTS"):
    sys.meta_path.insert(0, _PatchOnImport())
