"""Turn a config dataclass into argparse options and back, so every entry point has one config
dataclass (docs/design.md section 8) and the CLI never drifts from it."""

from __future__ import annotations

import argparse
import dataclasses
import types
from typing import Any, Union, get_args, get_origin, get_type_hints


def _base_type(hint: Any) -> Any:
    """``int | None`` -> ``int``; anything else unchanged."""
    if get_origin(hint) in (Union, types.UnionType):
        args = [a for a in get_args(hint) if a is not type(None)]
        return args[0] if len(args) == 1 else str
    return hint


def add_dataclass_options(parser: argparse.ArgumentParser, cls: type) -> None:
    """One ``--kebab-name`` option per field; defaults stay None so presets can fill them."""
    hints = get_type_hints(cls)
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        base = _base_type(hints[f.name])
        if base is bool:
            parser.add_argument(
                flag,
                dest=f.name,
                action=argparse.BooleanOptionalAction,
                default=None,
                help=f"(default: {f.default})",
            )
        elif base in (int, float, str):
            parser.add_argument(
                flag, dest=f.name, type=base, default=None, help=f"(default: {f.default})"
            )


def build_config(cls: type, args: argparse.Namespace, preset: dict[str, Any] | None = None) -> Any:
    """Dataclass defaults <- preset <- explicit CLI options."""
    values = dict(preset or {})
    for f in dataclasses.fields(cls):
        given = getattr(args, f.name, None)
        if given is not None:
            values[f.name] = given
    return cls(**values)


def add_ray_option(parser: argparse.ArgumentParser) -> None:
    """``--ray [ADDRESS]``: run on Ray (training.cluster.session); bare ``--ray`` starts a local
    one."""
    parser.add_argument(
        "--ray",
        nargs="?",
        const="local",
        metavar="ADDRESS",
        help="run on a Ray cluster: HOST:PORT, ray://HOST:PORT or auto; bare --ray starts a "
        "local one (needs pew-nav[cluster]; docs/cluster.md)",
    )


def add_collect_options(parser: argparse.ArgumentParser) -> None:
    """``--ray [ADDRESS] --workers N --sync-every K`` for the RL trainers
    (training.cluster.collect)."""
    add_ray_option(parser)
    parser.add_argument("--workers", type=int, help="with --ray: rollout actors (default 2)")
    parser.add_argument(
        "--sync-every",
        type=int,
        metavar="K",
        help="with --ray: learner updates between weight hand-outs to the actors (default 50)",
    )


def collection(args: argparse.Namespace) -> Any:
    """The RL trainers' ``collect`` (``training.rl.off_policy.Collection``) for the options of
    :func:`add_collect_options`: in this process, or with --ray on Ray rollout actors."""
    options = {"workers": args.workers, "sync_every": args.sync_every}
    given = {k: v for k, v in options.items() if v is not None}
    if args.ray is None:
        if given:
            flags = ", ".join("--" + k.replace("_", "-") for k in given)
            raise ValueError(f"{flags}: only with --ray")
        from training.rl.off_policy import local_collector

        return local_collector
    from training.cluster.collect import CollectConfig, RayCollection

    cfg = CollectConfig(address=args.ray, **given)
    if cfg.workers < 1 or cfg.sync_every < 1:
        raise ValueError("--workers and --sync-every must be at least 1")
    return RayCollection(cfg)


def _flatten(prefix: str, value: Any) -> list[str]:
    if isinstance(value, dict):
        return [item for k, v in value.items() for item in _flatten(f"{prefix}{k}.", v)]
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return _flatten(prefix, dataclasses.asdict(value))
    return [f"{prefix.rstrip('.')}={value}"]


def preset_help(presets: dict[str, Any], what: str = "") -> str:
    """``--preset`` help listing what each preset sets (budget, network, worlds), written from
    the preset tables themselves so the help cannot drift from them; settings not listed keep
    the config dataclass's defaults."""
    parts = []
    for name, preset in presets.items():
        items = _flatten("", preset)
        parts.append(f"{name}: {', '.join(items) if items else 'the config defaults'}")
    head = f"{what}; " if what else ""
    return head + "presets -- " + "; ".join(parts) + " (default: default)"
