"""The exceptions a client raises; each carries a message that names what failed."""

from __future__ import annotations


class DejavuError(Exception):
    """Every error of this package."""


class ConfigError(DejavuError):
    """The pipeline's config (or the iceoryx2 config it names) cannot be used; names the key."""


class IpcError(DejavuError):
    """iceoryx2 refused an operation (a service, port or wait); names the service."""


class ProtocolError(DejavuError):
    """A message with another protocol version (a client and a pipeline of different builds)."""


class QueryTimeout(DejavuError, TimeoutError):
    """The mapper did not answer in time (is ``dejavu up`` running with this prefix?)."""


class QueryRefused(DejavuError):
    """The mapper refused a query: ``status`` (code), ``status_name`` and the mapper's ``message``."""

    def __init__(self, status: int, status_name: str, message: str) -> None:
        super().__init__(f"mapper refused the query ({status_name}): {message}")
        self.status = status
        self.status_name = status_name
        self.message = message


class NotSubscribed(DejavuError):
    """The connection was opened without the stream asked for (see ``Client(...)`` options)."""
