"""The part of a pipeline's TOML config a client needs (``dejavu_protocol::Endpoint``; the
whole file is ``dejavu-config``'s).

Only ``[system]`` (the service prefix and the iceoryx2 config file) and ``[transport]`` (the
client-facing service limits, which must equal the running pipeline's) are read; the rest of
the file is left to the services. Relative paths are relative to the config file's folder.
"""

from __future__ import annotations

import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.9 / 3.10
    import tomli as tomllib

from .errors import ConfigError

#: ``[transport]`` defaults (``TransportConfig::default``).
_TRANSPORT_DEFAULTS = {
    "client_buffer": 1024,
    "client_history": 0,
    "max_clients": 16,
    "max_descriptor_dim": 65536,
}
_PREFIX = re.compile(r"^[A-Za-z0-9_\-/.]{1,100}$")


@dataclass(frozen=True)
class PipelineConfig:
    """What a client reads from a pipeline's config."""

    #: The config file (absolute).
    path: Path
    #: ``system.prefix``: every service name starts with it.
    prefix: str
    #: ``system.iceoryx2_config`` (absolute).
    iceoryx2_config: Path
    #: ``transport.client_buffer``: closures and acks a client buffers.
    client_buffer: int
    #: ``transport.client_history``: closures and acks replayed to a new client.
    client_history: int
    #: ``transport.max_clients``: clients connected at once.
    max_clients: int
    #: ``transport.max_descriptor_dim``: the longest descriptor a query may carry.
    max_descriptor_dim: int


def load(path: str | os.PathLike) -> PipelineConfig:
    """Reads ``path``; a missing file, bad TOML or a bad value raises :class:`ConfigError`."""
    shown = os.fspath(path)
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except OSError as e:
        raise ConfigError(f"config {shown}: cannot read: {e.strerror or e}") from e
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"config {shown}: {e}") from e
    real = Path(os.path.realpath(path))

    def section(name: str) -> dict:
        s = doc.get(name, {})
        if not isinstance(s, dict):
            raise ConfigError(f"config {shown}: key `{name}`: must be a table")
        return s

    system, transport = section("system"), section("transport")
    prefix = system.get("prefix", "dejavu")
    if not isinstance(prefix, str) or not _PREFIX.match(prefix):
        raise ConfigError(
            f"config {shown}: key `system.prefix`: '{prefix}' must be 1-100 characters of "
            "[A-Za-z0-9_-/.]"
        )
    ice = system.get("iceoryx2_config", "iceoryx2.toml")
    if not isinstance(ice, str) or not ice:
        raise ConfigError(f"config {shown}: key `system.iceoryx2_config`: must be a path")
    ice_path = Path(ice) if os.path.isabs(ice) else real.parent / ice

    def count(key: str, minimum: int) -> int:
        v = transport.get(key, _TRANSPORT_DEFAULTS[key])
        if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
            raise ConfigError(
                f"config {shown}: key `transport.{key}`: {v!r} must be an integer >= {minimum}"
            )
        return v

    return PipelineConfig(
        path=real,
        prefix=prefix,
        iceoryx2_config=ice_path,
        client_buffer=count("client_buffer", 1),
        client_history=count("client_history", 0),
        max_clients=count("max_clients", 1),
        max_descriptor_dim=count("max_descriptor_dim", 1),
    )
