"""A zenoh session config from ``pew-nav run``'s settings, or one line saying what is wrong.

zenoh reports a bad endpoint or config file as a ``ZError`` whose text is a Rust debug dump
with source paths, and ``--connect garbage``, ``--listen garbage`` or a missing or malformed
``--zenoh-config`` would end ``pew-nav run`` in a Python traceback. Here each is a
:class:`~pew_runtime.node.config.ConfigError` naming the setting and the value, raised before any
model is loaded or session opened.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import zenoh

from pew_runtime.cli.files import UserFileError, read_user_text
from pew_runtime.node.config import ConfigError, ZenohConfig
from pew_runtime.wire.transport import read_credentials, zenoh_config

ENDPOINT_FORM = "<protocol>/<address>[?<metadata>][#<config>], e.g. tcp/127.0.0.1:7447"


def _reason(exc: Exception) -> str:
    """zenoh's message without its Rust locations and debug wrapping, on one line."""
    text = " ".join(str(exc).split())
    text = re.sub(r" at /\S+", "", text)
    match = re.search(r'msg: "(.*?)"', text)
    return (match.group(1) if match else text)[:200]


def _check_endpoints(setting: str, endpoints: tuple[str, ...]) -> None:
    for endpoint in endpoints:
        try:
            zenoh.Config().insert_json5("connect/endpoints", json.dumps([endpoint]))
        except zenoh.ZError:
            raise ConfigError(
                f"{setting} endpoint {endpoint!r} is not a zenoh endpoint ({ENDPOINT_FORM})"
            ) from None


def checked_zenoh_config(z: ZenohConfig) -> zenoh.Config:
    """The session config ``pew-nav run`` opens; ConfigError names the setting at fault."""
    _check_endpoints("zenoh.connect", z.connect)
    _check_endpoints("zenoh.listen", z.listen)
    if z.config_file is not None:
        path = Path(z.config_file)
        if not path.exists():
            raise ConfigError(f"zenoh.config_file {path}: no such file")
        try:
            read_user_text(path)
        except UserFileError as exc:
            raise ConfigError(f"zenoh.config_file {path} {exc}") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"zenoh.config_file {path}: cannot be read as text: {exc}") from None
    if z.credentials_file is not None:
        try:
            read_credentials(z.credentials_file)
        except UserFileError as exc:
            raise ConfigError(f"zenoh.credentials_file {z.credentials_file} {exc}") from None
        except OSError as exc:
            raise ConfigError(
                f"zenoh.credentials_file {z.credentials_file}: {exc.strerror or exc}"
            ) from None
        except (ValueError, UnicodeDecodeError):
            raise ConfigError(
                f"zenoh.credentials_file {z.credentials_file} must hold one line 'user:password'"
            ) from None
    try:
        return zenoh_config(
            z.mode, z.listen, z.connect, z.config_file, credentials_file=z.credentials_file
        )
    except (zenoh.ZError, OSError, ValueError) as exc:
        where = f"zenoh.config_file {z.config_file}" if z.config_file else "zenoh settings"
        raise ConfigError(f"{where} is not a valid zenoh config: {_reason(exc)}") from None
