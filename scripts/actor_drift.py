"""How far a run's actor has moved since an earlier checkpoint: is a run that stays at its
starting level frozen, or still learning too slowly to show? A run keeps only its last
checkpoint, so the earlier actor is kept in a snapshot file first.

    python scripts/actor_drift.py RUN_OR_TRIAL_DIR --save SNAPSHOT   # the actor of the last checkpoint
    python scripts/actor_drift.py RUN_OR_TRIAL_DIR SNAPSHOT          # later: how far it has moved since

Prints the episodes of both, the largest change of one parameter, the change's norm over the
actor's (both over all actor tensors), how many tensors are unchanged to the bit, and the
largest first moment of the actor's Adam state (how far it is still being pushed).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from ehcama.io import load_checkpoint


def actor_of(run_dir: Path) -> tuple[dict[str, object], dict[str, torch.Tensor], float]:
    """``(counters, actor tensors, max |Adam first moment|)`` of the run's last checkpoint."""
    checkpoint = load_checkpoint(run_dir / "checkpoints" / "last.pt", map_location="cpu")
    actor = {k: v for k, v in checkpoint["learner"].items() if k.startswith("actor.")}
    moments = [s["exp_avg"] for s in checkpoint["optimizers"]["actor"]["state"].values() if "exp_avg" in s]
    push = max((float(m.abs().max()) for m in moments), default=0.0)
    return checkpoint["counters"], actor, push


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dir", type=Path, help="a run directory or an experiment's trial directory")
    parser.add_argument("snapshot", type=Path, nargs="?", help="a snapshot written earlier with --save")
    parser.add_argument("--save", type=Path, metavar="SNAPSHOT", help="write the actor of the last checkpoint there")
    args = parser.parse_args()
    run_dir = args.dir / "run" if (args.dir / "run" / "config.json").is_file() else args.dir
    if (args.snapshot is None) == (args.save is None):
        parser.error("give a SNAPSHOT to compare with, or --save SNAPSHOT to write one")
    if not (run_dir / "checkpoints" / "last.pt").is_file():
        parser.error(f"{run_dir} has no checkpoints/last.pt (a finished run keeps only policy.pt once they are deleted)")
    try:
        counters, actor, push = actor_of(run_dir)
    except ValueError as exc:  # a damaged checkpoint: one line (ehcama.io)
        parser.error(str(exc))
    if args.save is not None:
        torch.save({"run": str(run_dir.resolve()), "episodes": int(counters["episodes"]), "actor": actor}, args.save)
        print(f"{args.dir}: the actor at {counters['episodes']} episodes saved to {args.save}")
        return
    try:
        old = torch.load(args.snapshot, map_location="cpu", weights_only=True)
        before = old["actor"]
    except Exception as exc:  # noqa: BLE001 - torch raises UnpicklingError, RuntimeError, EOFError... on other files
        parser.error(f"{args.snapshot} is not a snapshot of this script ({type(exc).__name__})")
    if set(before) != set(actor) or any(before[k].shape != actor[k].shape for k in actor):
        parser.error(f"{args.snapshot} holds another network than {run_dir}'s actor (saved from {old.get('run')})")
    delta = {k: actor[k].double() - before[k].double() for k in actor}
    largest = max(float(d.abs().max()) for d in delta.values())
    moved = sum(float(d.square().sum()) for d in delta.values()) ** 0.5
    size = sum(float(before[k].double().square().sum()) for k in actor) ** 0.5
    same = sum(torch.equal(actor[k], before[k]) for k in actor)
    print(f"{args.dir}: {old['episodes']} -> {counters['episodes']} episodes ({counters['updates']} updates): "
          f"largest change of a parameter {largest:.3g}, |change| / |actor| = {moved / max(size, 1e-30):.3g}, "
          f"{same} of {len(actor)} tensors unchanged, largest Adam first moment {push:.3g}")  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
