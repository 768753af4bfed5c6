"""A connection to one running pipeline, over iceoryx2's Python API, with exactly the services,
settings and message types of ``dejavu_protocol::ports`` (what ``dejavu-client`` opens)."""

from __future__ import annotations

import ctypes
import os
import time
from typing import Any

import iceoryx2 as iox2
import numpy as np

from . import config as _config
from . import runtime, wire
from .errors import IpcError, NotSubscribed, ProtocolError, QueryRefused, QueryTimeout
from .types import Ack, Closure, MapStats, Match, Reply, StageStat

#: Ports of each client-facing service kept beyond ``transport.max_clients`` for ``dejavu up``
#: itself (``dejavu_protocol::ports::SUPERVISOR_PORTS``).
SUPERVISOR_PORTS = 2
#: Seconds a query waits for the mapper unless told otherwise (``dejavu query``'s default).
DEFAULT_TIMEOUT = 5.0

_FULL = (
    "ExceedsMaxSupportedSubscribers",
    "ExceedsMaxSupportedClients",
    "ExceedsMaxSupportedListeners",
    "ExceedsMaxSupportedNotifiers",
    "ExceedsMaxNumberOfNodes",
)


def _ipc_error(service: str, what: str, e: BaseException) -> IpcError:
    """``service '{name}': cannot {what}: {error}`` with the config's words for a limit hit."""
    message = f"{type(e).__name__}: {e}"
    if any(k in message for k in _FULL):
        message += (
            ": every slot is taken: the pipeline admits transport.max_clients clients at once "
            "(watch, query, stats; plus what dejavu up keeps for itself); raise "
            "transport.max_clients in the pipeline's config and restart it"
        )
    elif "DoesNotSupportRequestedAmountOf" in message:
        message += (
            ": the running pipeline was started with other limits: connect with the pipeline's "
            "own config (transport.max_clients must be the same)"
        )
    elif "IncompatibleTypes" in message:
        message += (
            ": the pipeline speaks another message layout (a dejavu build of another protocol "
            f"version than this client's {wire.PROTOCOL_VERSION})"
        )
    return IpcError(f"service '{service}': cannot {what}: {message}")


def _duration(seconds: float) -> Any:
    return iox2.Duration.from_secs_f64(max(0.0, float(seconds)))


def _check(what: str, seq: int, version: int) -> None:
    if version != wire.PROTOCOL_VERSION:
        raise ProtocolError(
            f"{what} seq {seq}: protocol version {version}, this client speaks version "
            f"{wire.PROTOCOL_VERSION}"
        )


class Client:
    """A connection to the pipeline named by ``config_path`` (its ``system.prefix``).

    ``closures``, ``candidates`` and ``acks`` choose the streams subscribed to (closures by
    default); the query port is opened at the first query. Works before the pipeline is up:
    closures published after the connection are received. ``handle_signals=True`` lets
    iceoryx2 catch SIGINT/SIGTERM (then :meth:`wait` returns False on them); by default Python
    keeps its own handling (Ctrl-C raises ``KeyboardInterrupt``).
    """

    def __init__(
        self,
        config_path: str | os.PathLike,
        name: str | None = None,
        *,
        closures: bool = True,
        candidates: bool = False,
        acks: bool = False,
        handle_signals: bool = False,
    ) -> None:
        self.config = _config.load(config_path)
        self._handle_signals = handle_signals
        ice = runtime.iceoryx2_config(self.config.iceoryx2_config)
        node_name = name or f"dejavu-py-{os.getpid()}"
        try:
            self._node = (
                iox2.NodeBuilder.new()
                .name(iox2.NodeName.new(node_name))
                .config(ice)
                .signal_handling_mode(
                    iox2.SignalHandlingMode.HandleTerminationRequests
                    if handle_signals
                    else iox2.SignalHandlingMode.Disabled
                )
                .create(iox2.ServiceType.Ipc)
            )
        except Exception as e:
            raise IpcError(f"iceoryx2 node '{node_name}': {type(e).__name__}: {e}") from e
        c = self.config
        self._max_nodes = c.max_clients + 8
        self._client_ports = c.max_clients + SUPERVISOR_PORTS
        self._closures = self._decision_subscriber("closures") if closures else None
        self._candidates = self._decision_subscriber("candidates") if candidates else None
        self._acks = self._small_subscriber("acks", wire.MapAck) if acks else None
        self._updates = self._listener(self.service("map_updates"))
        self._query: tuple[Any, Any] | None = None

    # -- service names and ports (dejavu_protocol::ports) ---------------------------------------

    def service(self, key: str) -> str:
        """The full name of a service (``closures`` -> ``{prefix}/closures``)."""
        return f"{self.config.prefix}/{wire.SERVICES[key]}"

    def _builder(self, name: str) -> Any:
        try:
            return self._node.service_builder(iox2.ServiceName.new(name))
        except Exception as e:
            raise _ipc_error(name, "name", e) from e

    def _event(self, name: str) -> Any:
        n = self.config.max_clients + 8
        try:
            return (
                self._builder(name)
                .event()
                .max_nodes(self._max_nodes)
                .max_listeners(n)
                .max_notifiers(n)
                .open_or_create()
            )
        except IpcError:
            raise
        except Exception as e:
            raise _ipc_error(name, "open or create event service", e) from e

    def _listener(self, name: str) -> Any:
        factory = self._event(name)
        try:
            return factory.listener_builder().create()
        except Exception as e:
            raise _ipc_error(name, "create listener", e) from e

    def _notifier(self, name: str) -> Any:
        factory = self._event(name)
        try:
            return factory.notifier_builder().create()
        except Exception as e:
            raise _ipc_error(name, "create notifier", e) from e

    def _small_subscriber(self, key: str, payload: type[ctypes.Structure]) -> Any:
        name, c = self.service(key), self.config
        try:
            factory = (
                self._builder(name)
                .publish_subscribe(payload)
                .max_publishers(2)
                .max_subscribers(self._client_ports)
                .max_nodes(self._max_nodes)
                .history_size(c.client_history)
                .subscriber_max_buffer_size(c.client_buffer)
                .subscriber_max_borrowed_samples(2)
                .enable_safe_overflow(True)
                .open_or_create()
            )
        except IpcError:
            raise
        except Exception as e:
            raise _ipc_error(name, "open or create", e) from e
        try:
            return factory.subscriber_builder().buffer_size(c.client_buffer).create()
        except Exception as e:
            raise _ipc_error(name, "create subscriber", e) from e

    def _decision_subscriber(self, key: str) -> Any:
        return self._small_subscriber(key, wire.LoopClosure)

    def _query_port(self) -> tuple[Any, Any]:
        if self._query is not None:
            return self._query
        name, c = self.service("query"), self.config
        try:
            factory = (
                self._builder(name)
                .request_response(iox2.Slice[ctypes.c_float], iox2.Slice[wire.Match])
                .request_header(wire.QueryHeader)
                .response_header(wire.ResponseHeader)
                .max_servers(2)
                .max_clients(self._client_ports)
                .max_nodes(self._max_nodes)
                .max_active_requests_per_client(2)
                .max_response_buffer_size(2)
                .enable_safe_overflow_for_requests(True)
                .enable_safe_overflow_for_responses(True)
                .open_or_create()
            )
        except IpcError:
            raise
        except Exception as e:
            raise _ipc_error(name, "open or create", e) from e
        try:
            port = (
                factory.client_builder()
                .initial_max_slice_len(c.max_descriptor_dim)
                .allocation_strategy(iox2.AllocationStrategy.Static)
                .create()
            )
        except Exception as e:
            raise _ipc_error(name, "create client", e) from e
        self._query = (port, self._notifier(self.service("query_ready")))
        return self._query

    # -- streams -------------------------------------------------------------------------------

    def wait(self, timeout: float | None = 1.0) -> bool:
        """Sleeps until the mapper publishes something (closure, ack, response) or ``timeout``
        seconds pass (``None``: no limit). True when woken by the mapper, False on timeout, or
        on SIGINT/SIGTERM with ``handle_signals=True``."""
        try:
            if timeout is None:
                events = self._updates.blocking_wait()
            else:
                events = self._updates.timed_wait(_duration(timeout))
        except Exception as e:
            # an interrupted wait: Python raises KeyboardInterrupt for a pending SIGINT
            if "Interrupt" in f"{type(e).__name__} {e}":
                return False
            raise _ipc_error(self.service("map_updates"), "wait", e) from e
        if self._handle_signals:
            try:
                self._node.wait(iox2.Duration.from_secs(0))
            except Exception:  # NodeWaitFailure: a termination request was caught
                return False
        return bool(events)

    @staticmethod
    def _drain(sub: Any, service: str, read: Any) -> list[Any]:
        out = []
        while True:
            try:
                s = sub.receive()
            except Exception as e:
                raise _ipc_error(service, "receive", e) from e
            if s is None:
                return out
            try:
                out.append(read(s.payload().contents))
            finally:
                s.delete()

    @staticmethod
    def _closure(c: wire.LoopClosure) -> Closure:
        _check("closure", c.query_seq, c.version)
        return Closure.from_wire(c)

    def closures(self) -> list[Closure]:
        """Loop closures received since the last call, in publication order."""
        if self._closures is None:
            raise NotSubscribed("this connection did not subscribe to closures (closures=True)")
        return self._drain(self._closures, self.service("closures"), self._closure)

    def candidates(self) -> list[Closure]:
        """Rejected candidates received since the last call: every tested frame that closed no
        loop, with its best place and why (``status``). Needs ``candidates=True``."""
        if self._candidates is None:
            raise NotSubscribed(
                "this connection did not subscribe to candidates (candidates=True)"
            )
        return self._drain(self._candidates, self.service("candidates"), self._closure)

    def acks(self) -> list[Ack]:
        """Map acknowledgements received since the last call. Needs ``acks=True``."""
        if self._acks is None:
            raise NotSubscribed("this connection did not subscribe to acks (acks=True)")

        def read(a: wire.MapAck) -> Ack:
            _check("ack", a.seq, a.version)
            return Ack.from_wire(a)

        return self._drain(self._acks, self.service("acks"), read)

    # -- queries -------------------------------------------------------------------------------

    def _request(
        self, kind: int, seq: int, k: int, descriptor: np.ndarray | None, timeout: float | None
    ) -> Reply:
        port, ready = self._query_port()
        name = self.service("query")
        n = 0 if descriptor is None else int(descriptor.shape[0])
        timeout = DEFAULT_TIMEOUT if timeout is None else float(timeout)
        try:
            req = port.loan_slice_uninit(n)
            h = req.user_header().contents
            h.version, h.kind, h.seq, h.k, h.dim = wire.PROTOCOL_VERSION, kind, seq, k, n
            if n:
                ctypes.memmove(req.payload_ptr, descriptor.ctypes.data, n * 4)
            pending = req.assume_init().send()
            ready.notify()
        except Exception as e:
            raise _ipc_error(name, "send the query", e) from e
        deadline = time.monotonic() + timeout
        while True:
            try:
                r = pending.receive()
            except Exception as e:
                raise _ipc_error(name, "receive the response", e) from e
            if r is not None:
                try:
                    return self._reply(r)
                finally:
                    r.delete()
            left = deadline - time.monotonic()
            if left <= 0:
                raise QueryTimeout(
                    f"no answer from the mapper on '{name}' within {timeout:g} s (is `dejavu up` "
                    f"running with system.prefix = '{self.config.prefix}'?)"
                )
            try:
                # the mapper notifies map/updates after each response
                self._updates.timed_wait(_duration(min(left, 0.05)))
            except Exception as e:
                raise _ipc_error(self.service("map_updates"), "wait", e) from e

    @staticmethod
    def _reply(r: Any) -> Reply:
        h = r.user_header().contents
        _check("response", 0, h.version)
        if h.status != wire.STATUS_OK:
            raise QueryRefused(
                h.status, wire.STATUS_NAMES.get(h.status, "unknown status"), h.message.text()
            )
        # the header's element count: the binding's Slice length is the sample's capacity
        n = r.header.number_of_elements
        matches = []
        if n:
            arr = (wire.Match * n).from_address(r.payload_ptr)
            matches = [Match(m.seq, m.stamp_ns, m.distance) for m in arr]
        count = min(h.stage_count, wire.MAX_STAGES)
        stages = [StageStat.from_wire(h.stages[i]) for i in range(count)]
        return Reply(matches=matches, stats=MapStats.from_wire(h.stats), stages=stages)

    def query_seq(self, seq: int, k: int = 5, timeout: float | None = None) -> Reply:
        """Best ``k`` matches of stored frame ``seq`` (frames within its exclusion window
        excluded). Raises :class:`QueryRefused` (e.g. an unknown seq) with the mapper's message,
        :class:`QueryTimeout` when no mapper answers within ``timeout`` seconds (default 5)."""
        if not 0 <= seq < wire.NO_SEQ or not 0 <= k < 2**32:
            raise ValueError(f"seq {seq} / k {k} out of range")
        return self._request(wire.QUERY_BY_SEQ, seq, k, None, timeout)

    def query_descriptor(
        self, descriptor: Any, k: int = 5, timeout: float | None = None
    ) -> Reply:
        """Best ``k`` matches of ``descriptor`` (a 1-D array of the map's dimension, converted to
        float32) over the whole map: "where am I?"."""
        d = np.ascontiguousarray(descriptor, dtype=np.float32)
        if d.ndim != 1 or d.shape[0] == 0:
            raise ValueError(f"a descriptor is a non-empty 1-D array, not shape {d.shape}")
        if d.shape[0] > self.config.max_descriptor_dim:
            raise ValueError(
                f"descriptor of {d.shape[0]} values is longer than transport.max_descriptor_dim "
                f"({self.config.max_descriptor_dim})"
            )
        if not 0 <= k < 2**32:
            raise ValueError(f"k {k} out of range")
        return self._request(wire.QUERY_BY_DESCRIPTOR, 0, k, d, timeout)

    def stats(self, timeout: float | None = None) -> Reply:
        """Map statistics and per-stage latency summaries (``matches`` is empty)."""
        return self._request(wire.QUERY_STATS, 0, 0, None, timeout)

    # -- lifetime ------------------------------------------------------------------------------

    def close(self) -> None:
        """Releases the ports (also done when the object is garbage-collected)."""
        ports = [self._closures, self._candidates, self._acks, self._updates]
        if self._query is not None:
            ports.extend(self._query)
        for p in ports:
            if p is not None:
                p.delete()
        self._closures = self._candidates = self._acks = self._query = None

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
