"""dejavu_client: a SLAM backend's connection to a running dejavu pipeline, in Python.

Pure Python over iceoryx2's own Python package: the same services, settings and message
layouts as the Rust ``dejavu-client`` (ctypes mirrors in :mod:`dejavu_client.wire`, checked
against the layout the Rust side measures).

    from dejavu_client import Client

    client = Client("configs/default.toml")
    while True:
        client.wait(timeout=1.0)
        for c in client.closures():
            print(c.query_seq, c.match_seq, c.confidence)
"""

from . import wire
from .client import Client
from .config import PipelineConfig
from .errors import (
    ConfigError,
    DejavuError,
    IpcError,
    NotSubscribed,
    ProtocolError,
    QueryRefused,
    QueryTimeout,
)
from .types import Ack, Closure, MapStats, Match, Reply, StageStat

__all__ = [
    "Ack",
    "Client",
    "Closure",
    "ConfigError",
    "DejavuError",
    "IpcError",
    "MapStats",
    "Match",
    "NotSubscribed",
    "PipelineConfig",
    "ProtocolError",
    "QueryRefused",
    "QueryTimeout",
    "Reply",
    "StageStat",
    "wire",
]
__version__ = "0.1.0"
