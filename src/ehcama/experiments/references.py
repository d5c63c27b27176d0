"""The reference policies on the trials' own evaluation episodes.

Every trial of seed ``s`` evaluated at N UAVs runs episodes 0 to E-1 of the evaluation seed
``s + EVAL_SEED_OFFSET`` (:func:`ehcama.experiments.trial.trial_episodes`). The ``random`` and
``heuristic`` policies (``ehcama.envs.policies``) run on exactly those episodes here, so an
experiment's tables can put each method next to them episode by episode (the heuristic sees the
global state: it is the bar a learned swarm has to clear, not a method of the paper).

Each (policy, scenario, seed, episodes) is computed once and kept in
``<experiment dir>/references/``; the files are small and the next driver reads them back.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from ehcama.evaluation import METRICS
from ehcama.experiments.plan import ExperimentPlan, config_digest

REFERENCE_POLICIES: tuple[str, ...] = ("random", "heuristic")


def reference_label(policy: str) -> str:
    """A reference policy's name in tables (never a method of the registry)."""
    return f"{policy} (reference)"


def reference_rows(plan: ExperimentPlan, rows: list[dict[str, Any]], out: Path) -> list[dict[str, Any]]:
    """Rows like a trial's (method ``"<policy> (reference)"``) of each reference policy for every
    (evaluated N, seed, episodes) of the rows of policies evaluated at the N they were trained at
    (trained N = evaluated N), and in transfer also of the transferred policies' rows: a reference
    policy needs no training, so there it stands beside them at every evaluated N, with their
    trained N (the source), which pairs it with EHCAMA's transferred policy in the few-seed
    statistics. (A transferred policy's only other yardstick is one trained at that N, which the
    budget gives at few team sizes.)"""
    from ehcama.envs.config import ReconConfig
    from ehcama.envs.policies import make_policy
    from ehcama.experiments.trial import trial_episodes
    from ehcama.io import atomic_write_json

    scenarios = {(t.uavs, t.seed): t.config["env"] for t in plan.trials if "env" in t.config}
    source = plan.transfer_from if plan.experiment == "transfer" else None
    wanted = sorted({(int(r["trained_uavs"]), int(r["eval_uavs"]), int(r["seed"]), int(r["eval_episodes"])) for r in rows
                     if int(r["trained_uavs"]) in (int(r["eval_uavs"]), source)})  # fmt: skip
    out_rows = []
    for trained, n, seed, episodes in wanted:
        env = scenarios.get((n, seed)) or next(iter(scenarios.values()), None)
        if env is None:
            continue
        scenario = replace(ReconConfig.from_dict(env), num_uavs=n)
        digest = config_digest(scenario.to_dict())
        for policy in REFERENCE_POLICIES:
            path = Path(out) / "references" / f"{policy}-n{n}-s{seed}-e{episodes}-{digest}.json"
            data = _read(path)
            if data is None:
                per_episode = trial_episodes(make_policy(policy, seed=seed), scenario, episodes, seed)
                data = {"policy": policy, "uavs": n, "seed": seed, "episodes": episodes,
                        "per_episode": {m: [float(v) for v in per_episode[m]] for m in METRICS}}  # fmt: skip
                path.parent.mkdir(parents=True, exist_ok=True)
                atomic_write_json(path, data)
            out_rows.append({"method": reference_label(policy), "trained_uavs": trained, "eval_uavs": n, "seed": seed,
                             "eval_episodes": episodes, **{m: float(np.mean(data["per_episode"][m])) for m in METRICS},
                             "per_episode": data["per_episode"]})  # fmt: skip
    return out_rows


def _read(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return data if isinstance(data, dict) and isinstance(data.get("per_episode"), dict) else None
