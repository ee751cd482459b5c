"""One checkpoint format for every trained network, so export and evaluation load any of them.

A checkpoint is a ``torch.save`` dict:

``role``      what the network is (see ``ROLES``);
``model``     state_dict of the deployable network (the actor for DDPG, the online Q-net for DQN);
``net``       keyword arguments that rebuild that network's shape;
``spec``      the spec dict it was trained for;
``config``    the resolved training config; ``step`` and ``wall_s`` how far it got;
``train_state`` (optional) whatever else resuming needs (critic, targets, optimisers, replay);
``worlds``    (optional) ``{"trained": [names], "selected": [names]}``: the worlds it learned
              on and the worlds a choice of it was made on (``pew-nav eval`` warns on overlap);
``reward``    (optional) the env's reward constants (``{"r_arrive": 20.0, ...}``, see
              :func:`reward_of`); a run refuses to resume on another reward.

Checkpoints hold tensors and plain data only (dicts, lists, tuples, str, int, float, bool,
None): :func:`save_checkpoint` turns numpy arrays into tensors and numpy scalars into Python
numbers, and :func:`read_checkpoint` loads with ``torch.load(weights_only=True)``, so a crafted
checkpoint cannot run code when training resumes, exports or publishes it (issue 12, defect 8).
A file that needs more is refused with a message saying how to convert it if it is trusted:
``python -m training.nets.checkpoint --convert FILE``.
"""

from __future__ import annotations

import argparse
import dataclasses
import pickle
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pew_runtime.contract.roles import TRAINED_ROLES
from pew_runtime.contract.spec import Spec
from training.nets.pew import PewNet, PewNetConfig, PewOnly
from training.nets.policy import Actor, QNet, hl_obs_scale, ll_obs_scale

# role -> what a checkpoint of it is: the trained roles of pew_runtime.contract.roles
ROLES = TRAINED_ROLES


def build_network(role: str, spec: Spec, net: dict[str, Any]) -> torch.nn.Module:
    """Rebuild the deployable network of a role from its ``net`` keyword arguments."""
    if role == "pew":
        cfg = dict(net)
        ablation = cfg.pop("ablation", "none")
        if "resnet_blocks" in cfg:
            cfg["resnet_blocks"] = tuple(cfg["resnet_blocks"])
        model = PewNet(spec, PewNetConfig(**cfg))
        if ablation == "occupancy-only":
            return PewOnly(model, keep="occupancy")
        if ablation == "rgb-only":
            return PewOnly(model, keep="rgb")
        return model
    # The input scale is a buffer in the state dict, so the saved one wins at load; building
    # from the spec only fixes its size (``obs_dim`` overrides it for non-navigation tasks).
    if role in ("ll", "ddpg-flat"):
        scale = _scale(net, ll_obs_scale(spec))
        return Actor(scale, hidden=net.get("hidden", 512))
    if role in ("hl", "hl-lidar", "hl-lidar-rgb"):
        extra = {"hl": None, "hl-lidar": 0, "hl-lidar-rgb": net.get("rgb_features", 0)}[role]
        hidden = tuple(net.get("hidden", (512, 256)))
        n_actions = net.get("n_actions", spec.subgoals.n_actions)
        return QNet(_scale(net, hl_obs_scale(spec, extra)), n_actions, hidden)  # type: ignore[arg-type]
    if role == "ddqn-discrete":
        hidden = tuple(net.get("hidden", (512, 256)))
        scale = _scale(net, hl_obs_scale(spec, 0))
        return QNet(scale, net.get("n_actions", 5), hidden)  # type: ignore[arg-type]
    raise ValueError(f"unknown role {role!r}; known: {', '.join(ROLES)}")


def plain(obj: Any) -> Any:
    """``obj`` with numpy arrays as tensors and numpy scalars as Python numbers, recursively:
    what ``torch.load(weights_only=True)`` accepts. Anything else non-plain is an error here,
    at save time, rather than a checkpoint that cannot be read back."""
    if isinstance(obj, np.generic):  # first: np.float64 is also a float, but pickles as numpy
        return obj.item()
    if obj is None or type(obj) in (str, bool, int, float) or isinstance(obj, torch.Tensor):
        return obj
    for kind in (bool, str, int, float):  # enums and other subclasses pickle as their class
        if isinstance(obj, kind):
            return kind(obj.value if kind is str and hasattr(obj, "value") else obj)
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(obj))
    if isinstance(obj, dict):
        if type(obj) is not dict and all(isinstance(v, torch.Tensor) for v in obj.values()):
            return obj  # a state_dict (OrderedDict of tensors): kept whole, with its _metadata
        return {k: plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(plain(v) for v in obj)
    raise TypeError(f"a checkpoint holds tensors and plain data only, not {type(obj).__name__}")


def read_checkpoint(path: Path) -> dict[str, Any]:
    """The checkpoint dict, loaded with ``weights_only=True`` (no code runs while loading).

    Raises FileNotFoundError, or ValueError naming the file and, for one that holds Python
    objects, how to convert it if its source is trusted."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        state = torch.load(path, weights_only=True, map_location="cpu")
    except pickle.UnpicklingError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(
            f"{path} is not a weights-only checkpoint (it holds Python objects, which could run "
            f"code when loaded: {first[:160]}); if you trust its source, convert it with "
            f"'python -m training.nets.checkpoint --convert {path}'"
        ) from None
    except Exception as exc:  # torch raises several types for a damaged file
        raise ValueError(f"{path} is not a readable checkpoint: {exc}") from exc
    if not isinstance(state, dict):
        raise ValueError(f"{path} is not a pew-nav checkpoint (not a dict)")
    return state


def convert_checkpoint(path: Path) -> bool:
    """Re-save a *trusted* checkpoint so it loads with ``weights_only=True``; returns whether
    it needed converting. This is the one place that unpickles arbitrary objects, on request."""
    path = Path(path)
    try:
        read_checkpoint(path)
        return False
    except ValueError:
        pass
    state = torch.load(path, weights_only=False, map_location="cpu")  # trusted: the caller said
    tmp = path.with_suffix(".tmp")
    torch.save(plain(state), tmp)
    tmp.replace(path)
    read_checkpoint(path)  # it reads back safely now
    return True


def _scale(net: dict[str, Any], default: torch.Tensor) -> torch.Tensor:
    return torch.ones(net["obs_dim"]) if "obs_dim" in net else default


def save_checkpoint(
    path: Path,
    *,
    role: str,
    model: torch.nn.Module,
    net: dict[str, Any],
    spec: Spec,
    config: dict[str, Any],
    step: int,
    wall_s: float,
    **extra: Any,
) -> Path:
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    state = {
        "role": role,
        "model": model.state_dict(),
        "net": net,
        "spec": spec.to_dict(),
        "config": config,
        "step": step,
        "wall_s": wall_s,
        **extra,
    }
    torch.save(plain(state), tmp)
    tmp.replace(path)  # atomic: an interrupted save never leaves a half-written checkpoint
    return path


def save_fresh_checkpoint(
    path: Path, role: str, spec: Spec, net: dict[str, Any], seed: int = 0
) -> Path:
    """A freshly initialised (seeded) network of ``role`` saved as a checkpoint: what export,
    runtime tests and benchmarks need before (or without) trained models."""
    torch.manual_seed(seed)
    model = build_network(role, spec, net)
    return save_checkpoint(
        path, role=role, model=model, net=net, spec=spec, config={}, step=0, wall_s=0.0
    )


def load_checkpoint(path: Path) -> tuple[torch.nn.Module, Spec, dict[str, Any]]:
    """(network in eval mode, its spec, the checkpoint dict)."""
    path = Path(path)
    state = read_checkpoint(path)
    for key in ("role", "model", "net", "spec"):
        if key not in state:
            raise ValueError(f"{path} is not a pew-nav checkpoint (no '{key}')")
    spec = Spec.from_dict(state["spec"])
    try:
        model = build_network(state["role"], spec, state["net"])
        model.load_state_dict(state["model"])
    except (TypeError, KeyError, RuntimeError) as exc:  # role, net and weights disagree
        raise ValueError(
            f"{path}: its network does not match its role {state['role']!r} ({exc})"
        ) from exc
    return model.eval(), spec, state


def checkpoint_worlds(path: Path) -> dict[str, list[str]] | None:
    """The worlds a checkpoint records: ``{"trained": [...], "selected": [...]}`` (world names:
    ``seed-N``, ``val-03``, ...), or None for a checkpoint from before the splits existed."""
    worlds = read_checkpoint(path).get("worlds")
    if worlds is None:
        return None
    return {k: list(worlds.get(k, ())) for k in ("trained", "selected")}


def trained_on(env: Any, previous: dict[str, list[str]] | None = None) -> dict[str, list[str]]:
    """The ``worlds`` entry of a checkpoint trained in ``env``: every world it has run in so far
    (``worlds_seen`` of a streamed env, else its ``.worlds``)."""
    seen = getattr(env, "worlds_seen", None)
    names = set(seen if seen is not None else {w.world.name for w in getattr(env, "worlds", [])})
    names |= set((previous or {}).get("trained", ()))  # a resumed run keeps its earlier homes
    return {"trained": sorted(names), "selected": list((previous or {}).get("selected", ()))}


def reward_of(env: Any) -> dict[str, float]:
    """The ``reward`` entry of a checkpoint trained in ``env``: its config's reward constants
    (the ``r_*`` fields and ``c_d``), so a checkpoint says which reward it learned."""
    cfg = getattr(env, "cfg", None)
    if cfg is None or not dataclasses.is_dataclass(cfg):
        return {}
    names = [f.name for f in dataclasses.fields(cfg) if f.name.startswith("r_") or f.name == "c_d"]
    return {name: float(getattr(cfg, name)) for name in names}


def same_reward(
    ckpt: Path, stored: dict[str, float], env_reward: dict[str, float]
) -> dict[str, float]:
    """``env_reward``, after refusing to resume a checkpoint trained on another reward. Only
    the constants both name are compared: one written before checkpoints recorded the reward
    (``stored`` empty), or before a constant existed (its default then), resumes as before."""
    common = stored.keys() & env_reward.keys()
    if any(stored[k] != env_reward[k] for k in common):
        raise ValueError(
            f"{ckpt} was trained with the reward {stored}, this run's is {env_reward}; "
            "use another --out"
        )
    return env_reward


def main(argv: list[str] | None = None) -> int:
    """``python -m training.nets.checkpoint --convert FILE...``: re-save trusted checkpoints."""
    p = argparse.ArgumentParser(prog="python -m training.nets.checkpoint")
    p.add_argument("--convert", nargs="+", type=Path, required=True, metavar="FILE")
    args = p.parse_args(argv)
    for path in args.convert:
        try:
            done = convert_checkpoint(path)
        except (OSError, ValueError, TypeError) as exc:
            print(f"error: {path}: {exc}", file=sys.stderr)
            return 1
        print(f"{path}: {'converted' if done else 'already weights-only'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
