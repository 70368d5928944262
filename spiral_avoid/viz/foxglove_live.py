"""Foxglove live view: the flight's topics served over the Foxglove WebSocket protocol.

A :class:`FoxgloveLive` starts foxglove-sdk's WebSocket server (``foxglove.start_server``) at once,
so that a port in use is a one-line error before the graph starts, and advertises one channel per
topic of :data:`LIVE_TOPICS`. :meth:`FoxgloveLive.attach` then starts a small rclpy node in its own
context and thread that subscribes to those topics with ``raw=True`` and forwards the serialized
messages unchanged.

Why ROS 2 messages (schema encoding ``ros2msg``, message encoding ``cdr``) and not Foxglove
schemas: the bags the launcher records hold exactly these bytes under the same topic names, so one
layout (``foxglove/spiral_avoid_layout.json``) and the same message paths (``/sim/range.data``,
``/supervisor/mode.data``, ...) work live and on a recorded ``.mcap``; Foxglove renders
``geometry_msgs/PoseStamped`` in its 3D panel and plots every numeric field; and forwarding the raw
CDR costs no re-serialization in the launcher's process.

A failure of the live view never affects the flight: every error after the server started is
caught and reported once on stderr, and in :meth:`FoxgloveLive.report`.
"""

from __future__ import annotations

import contextlib
import sys
import threading
from collections.abc import Sequence
from typing import IO, Any

from spiral_avoid.core.errors import SpiralAvoidError
from spiral_avoid.nodes import topics

DEFAULT_PORT = 8765
"""Foxglove's default WebSocket port (what the app's "Foxglove WebSocket" source proposes)."""
DEFAULT_HOST = "127.0.0.1"

LIVE_TOPICS: tuple[topics.Topic, ...] = (
    topics.TRUTH_OWN,
    topics.TRUTH_INTRUDER,
    topics.TRUTH_RANGE,
    topics.J_PSI,
    topics.MODE,
    topics.DECISION,
    topics.SETPOINT,
    topics.CAMERA_BEARING,
    topics.ENCOUNTER,
)
"""Topics served live: the tracks, range, J_psi*, mode, decision, setpoint, bearing and the
encounter record (its ``epsilon`` is the J_psi* threshold of the layout's plot)."""

NODE_NAME = "foxglove_live"


def served_name(topic: topics.Topic) -> str:
    """The Foxglove channel (and bag) name of ``topic``: its name resolved in the root namespace."""
    return "/" + topic.name.lstrip("/")


class LiveViewError(SpiralAvoidError):
    """The live view cannot start (bad port, port in use, no schema): one line."""


def check_port(port: int) -> None:
    """Raise :class:`LiveViewError` unless ``port`` is a TCP port (0 = any free port)."""
    if not 0 <= port <= 65535:
        raise LiveViewError(f"--foxglove {port}: expected a TCP port 0..65535 (0 = any free port)")


def _schema(type_name: str) -> Any:
    """The ``ros2msg`` schema of ``type_name`` with its dependencies (what rosbag2 writes to MCAP)."""
    import foxglove
    from spiral_avoid.bags.schemas import message_definition, normalize_type

    name = normalize_type(type_name)
    return foxglove.Schema(name=name, encoding="ros2msg", data=message_definition(name).encode("utf-8"))


class FoxgloveLive:
    """The live server and its ROS 2 bridge; use :meth:`close` (or ``with``) to stop both.

    ``port`` 0 binds any free port (see :attr:`port`). Raises :class:`LiveViewError` in one line
    if the server cannot start.
    """

    def __init__(
        self,
        port: int = DEFAULT_PORT,
        *,
        host: str = DEFAULT_HOST,
        live_topics: Sequence[topics.Topic] = LIVE_TOPICS,
        log: IO[str] | None = None,
    ) -> None:
        check_port(port)
        self._log = log if log is not None else sys.stderr
        self._warned: set[str] = set()
        self._lock = threading.Lock()
        self.counts: dict[str, int] = {served_name(t): 0 for t in live_topics}
        """Messages forwarded per topic."""
        self.errors: list[str] = []
        self._topics = tuple(live_topics)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._ros: Any = None
        self._attached = False
        self._latched = {served_name(t) for t in self._topics if t.latched}
        self._last: dict[str, bytes] = {}
        """Last message of each latched topic (mode, decision, encounter): replayed to a client that
        subscribes later, as transient-local durability does for a late ROS 2 subscriber."""
        try:
            from foxglove.channel import Channel

            import foxglove
        except ImportError as exc:
            raise LiveViewError(f"--foxglove needs the foxglove-sdk package ({exc})") from exc
        self._ctx = foxglove.Context()
        try:
            self._channels = {
                served_name(t): Channel(served_name(t), schema=_schema(t.type_name), message_encoding="cdr",
                                        context=self._ctx)
                for t in self._topics
            }
        except Exception as exc:
            raise LiveViewError(f"--foxglove: cannot build the channels: {' '.join(str(exc).split())}") from exc
        try:
            listener: Any = _Listener(self)  # implements the one callback of the ServerListener protocol it needs
            self._server: Any = foxglove.start_server(
                name="spiral_avoid", host=host, port=port, context=self._ctx, server_listener=listener
            )
        except Exception as exc:  # FoxgloveError "Failed to bind port: Address already in use"
            raise LiveViewError(f"--foxglove {port}: cannot serve on {host}:{port}: "
                                f"{' '.join(str(exc).split())}") from exc
        self.host = host
        self.port = int(self._server.port)
        """The port bound (the free one chosen when asked for 0)."""

    @property
    def url(self) -> str:
        """The WebSocket URL to open in Foxglove."""
        return f"ws://{self.host}:{self.port}"

    def __enter__(self) -> FoxgloveLive:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- failures: logged once, never raised -------------------------------------------------------

    def _warn_once(self, key: str, message: str) -> None:
        with self._lock:
            if key in self._warned:
                return
            self._warned.add(key)
            self.errors.append(message)
        with contextlib.suppress(Exception):  # a closed stderr must not break anything either
            print(f"spiral-avoid-launch: foxglove live view: {message} (the flight goes on)", file=self._log,
                  flush=True)

    # --- ROS 2 side -------------------------------------------------------------------------------

    def attach(self, *, domain_id: int | None = None, namespace: str = "") -> bool:
        """Start the bridge node (own rclpy context and thread) in ``domain_id`` (None: ROS_DOMAIN_ID).

        Idempotent; returns whether the bridge runs. Errors are logged once, never raised.
        """
        if self._attached:
            return self._thread is not None
        self._attached = True
        try:
            self._ros = _Bridge(self, domain_id=domain_id, namespace=namespace)
        except Exception as exc:
            self._warn_once("attach", f"cannot subscribe: {type(exc).__name__}: {exc}")
            return False
        self._thread = threading.Thread(target=self._spin, name="foxglove_live", daemon=True)
        self._thread.start()
        return True

    def on_spin(self, mon: Any, graph: Any) -> None:
        """``run_graph``'s ``on_spin`` hook: attach on the first call (the graph's env is set by then)."""
        if self._attached:
            return
        try:
            domain: int | None = int(graph.env["ROS_DOMAIN_ID"])
        except Exception:
            domain = None  # rclpy's default: ROS_DOMAIN_ID, which run_graph has set
        try:
            self.attach(domain_id=domain, namespace=str(getattr(graph.cfg, "namespace", "") or ""))
        except Exception as exc:  # never into the flight loop
            self._attached = True
            self._warn_once("attach", f"cannot start the bridge: {type(exc).__name__}: {exc}")

    def _spin(self) -> None:
        while not self._stop.is_set():
            try:
                self._ros.executor.spin_once(timeout_sec=0.05)
            except Exception as exc:
                if self._stop.is_set():
                    return
                self._warn_once("spin", f"bridge stopped: {type(exc).__name__}: {exc}")
                return

    def forward(self, topic: str, data: bytes) -> None:
        """Log one serialized (CDR) message of ``topic`` on its channel; errors logged once."""
        try:
            payload = bytes(data)
            if topic in self._latched:
                self._last[topic] = payload
            self._channels[topic].log(payload)
            self.counts[topic] += 1
        except Exception as exc:
            self._warn_once(f"log:{topic}", f"cannot forward {topic}: {type(exc).__name__}: {exc}")

    def replay_latched(self, topic: str) -> None:
        """Log again the last message of latched ``topic`` (a client just subscribed to it).

        The SDK logs to every subscriber of the channel: the others see the state message twice,
        which a state panel shows unchanged."""
        payload = self._last.get(topic)
        if payload is None:
            return
        try:
            self._channels[topic].log(payload)
        except Exception as exc:
            self._warn_once(f"replay:{topic}", f"cannot replay {topic}: {type(exc).__name__}: {exc}")

    # --- end --------------------------------------------------------------------------------------

    def report(self) -> dict[str, Any]:
        """Where it served and what: for the launcher's outcome record."""
        return {
            "url": self.url,
            "host": self.host,
            "port": self.port,
            "topics": [served_name(t) for t in self._topics],
            "messages": dict(self.counts),
            "errors": list(self.errors),
        }

    def close(self) -> None:
        """Stop the bridge and the server (never raises; idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._ros is not None:
            try:
                self._ros.close()
            except Exception as exc:
                self._warn_once("close", f"bridge shutdown: {type(exc).__name__}: {exc}")
            self._ros = None
        server, self._server = getattr(self, "_server", None), None
        if server is not None:
            try:
                server.stop()
            except Exception as exc:
                self._warn_once("stop", f"server stop: {type(exc).__name__}: {exc}")


class _Listener:
    """foxglove-sdk's ``ServerListener``: a new subscription to a latched topic gets its last message."""

    def __init__(self, live: FoxgloveLive) -> None:
        self._live = live

    def on_subscribe(self, client: Any, channel: Any) -> None:
        try:
            self._live.replay_latched(str(channel.topic))
        except Exception as exc:  # never into the server's thread
            self._live._warn_once("listener", f"subscribe callback: {type(exc).__name__}: {exc}")


class _Bridge:
    """The rclpy side: a node in its own context whose raw subscriptions feed :meth:`FoxgloveLive.forward`."""

    def __init__(self, live: FoxgloveLive, *, domain_id: int | None, namespace: str) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.signals import SignalHandlerOptions

        from spiral_avoid.bags.schemas import msg_class

        self.context = rclpy.Context()  # type: ignore[attr-defined]
        kwargs: dict[str, Any] = {} if domain_id is None else {"domain_id": domain_id}
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO, **kwargs)
        try:
            self.node = Node(NODE_NAME, namespace=namespace or None, context=self.context)
            self.executor = SingleThreadedExecutor(context=self.context)
            self.executor.add_node(self.node)
            self.subs = [
                self.node.create_subscription(
                    msg_class(t.type_name), t.name, self._cb(live, served_name(t)),
                    # What the nodes request: matches every standard publisher (topics.subscription_qos);
                    # deep enough for a 40 Hz stream between two spins.
                    topics.subscription_qos(t, depth=50), raw=True,
                )
                for t in live._topics
            ]
        except Exception:
            self.close()
            raise

    @staticmethod
    def _cb(live: FoxgloveLive, topic: str) -> Any:
        def cb(data: bytes) -> None:
            live.forward(topic, data)
        return cb

    def close(self) -> None:
        node = getattr(self, "node", None)
        executor = getattr(self, "executor", None)
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        if node is not None:
            node.destroy_node()
        if self.context.ok():
            self.context.shutdown()
