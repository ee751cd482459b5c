"""``pew-nav train ll-eval``: the LL policy alone on the IV-A subgoal task, greedily.

Subgoals are drawn as in training (free, 0.5 m or more away, inside a 4 m square) but on
worlds the LL never saw (the ``val`` suite by default: this is how an LL checkpoint is chosen,
so it must never look at the test worlds), and the actor acts without
exploration noise. Each robot slot runs episodes until ``episodes`` have finished; outcomes
are arrival within the subgoal radius, collision, or the 10 s timeout. ``chain`` > 0 starts
that share of the episodes after an arrival where it ended, moving, as an HL's next subgoal
does (``LLEnvConfig.chain_prob``).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

from tqdm import tqdm

from pew_runtime.contract.spec import DEFAULT_SPEC, Spec
from sim_bridge.grid.actuation import named_actuation
from sim_bridge.worlds.catalog import load_world
from sim_bridge.worlds.splits import entry_worlds, expand_entries
from training.envs.hl import check_collision_margin
from training.envs.ll import LLEnvConfig, LLVecEnv
from training.evaluation.evaluate import wilson_interval
from training.methods import actor_policy
from training.worlds.nav_worlds import NavWorld


def evaluate_ll(
    checkpoint: Path,
    worlds: tuple[str, ...] = ("val",),
    episodes: int = 400,
    seed: int = 0,
    spec: Spec = DEFAULT_SPEC,
    progress: bool = True,
    actuation: str = "ideal",
    chain: float = 0.0,
    collision_margin_m: float = 0.0,
) -> dict[str, Any]:
    """``actuation``: "ideal" (the command is the motion) or "robot" (dynamics drawn per
    episode from ``ROBOT_RANGES``, sim_bridge.grid.actuation). ``collision_margin_m``: a collision
    already this near an occupied cell (``LLEnvConfig.collision_margin_m``)."""
    if episodes <= 0:
        raise ValueError("episodes must be positive")
    if not 0.0 <= chain <= 1.0:
        raise ValueError(f"chain must be in [0, 1], got {chain}")
    check_collision_margin(collision_margin_m)
    actuation_cfg = named_actuation(actuation)
    names = [w for entry in expand_entries(worlds) for w in entry_worlds(entry)]
    navs = [NavWorld(load_world(w), spec) for w in names]
    cfg = replace(
        LLEnvConfig(),
        n_envs=min(16, episodes),
        world_seeds=(),
        actuation=actuation_cfg,
        chain_prob=chain,
        collision_margin_m=collision_margin_m,
    )
    env = LLVecEnv(cfg, spec, seed=seed, worlds=navs)
    policy = actor_policy(checkpoint)
    counts = {"arrived": 0, "collision": 0, "timeout": 0}
    moving = dict.fromkeys(counts, 0)  # outcomes of the episodes that began moving
    started_moving = set()  # slots whose current episode began where the last one arrived
    obs = env.reset(seed=seed)
    done_total = 0
    with tqdm(total=episodes, desc="ll-eval", unit="episode", disable=not progress) as bar:
        while done_total < episodes:
            obs, _, _, _, info = env.step(policy(obs))
            done_idx = info.get("done_idx", [])
            for k in done_idx:
                if done_total >= episodes:
                    break
                outcome = (
                    "arrived"
                    if info["arrived"][k]
                    else "collision"
                    if info["collided"][k]
                    else "timeout"
                )
                counts[outcome] += 1
                if k in started_moving:
                    moving[outcome] += 1
                done_total += 1
                bar.update(1)
            for j, k in enumerate(done_idx):
                (started_moving.add if info["chained"][j] else started_moving.discard)(int(k))
    lo, hi = wilson_interval(counts["arrived"], episodes)
    return {
        "checkpoint": str(checkpoint),
        "worlds": list(worlds),
        "episodes": episodes,
        "seed": seed,
        "actuation": actuation,
        "success_rate": counts["arrived"] / episodes,
        "success_ci95": [lo, hi],
        "collision_rate": counts["collision"] / episodes,
        "timeout_rate": counts["timeout"] / episodes,
        "chain": chain,
        "collision_margin_m": collision_margin_m,
        "moving_starts": {"episodes": sum(moving.values()), **moving},
    }
