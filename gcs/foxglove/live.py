"""`mqs run --foxglove`: a run served live to the Foxglove app over the SDK's WebSocket server.

`FoxgloveLive` takes steps as the Rerun `LiveView` does (`on_step` from the in-process engine,
`add` from the SITL's evaluation feed) and sends the same topics and messages as the log's
(`gcs.foxglove.scene`), at most `rate_hz` of wall time: the steps in between are skipped, not
queued, so a slow client never holds the run back. The static scene (obstacles, plan) is sent
at the start and again after any client subscribes, so a late client gets it too.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from types import TracebackType
from typing import Any

import foxglove
import numpy as np
from foxglove.websocket import ServerListener

from gcs.errors import MqsError
from gcs.foxglove.scene import (
    METRICS_SCHEMA,
    FoxgloveScene,
    estimate_messages,
    metrics_record,
    static_messages,
    truth_messages,
)
from gcs.logbook import topics
from gcs.logbook.runlog import min_separation_m

DEFAULT_PORT = 8765  # the Foxglove WebSocket default
DEFAULT_RATE_HZ = 30.0


class _Subscribed(ServerListener):
    """Notes that a client subscribed: the static scene is due again."""

    def __init__(self) -> None:
        self.due = threading.Event()

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self.due.set()


class FoxgloveLive:
    """A run observer serving the run to Foxglove on ws://`host`:`port` (0: a free port)."""

    def __init__(
        self,
        scene: FoxgloveScene,
        *,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        rate_hz: float = DEFAULT_RATE_HZ,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not (np.isfinite(rate_hz) and rate_hz > 0):
            raise MqsError(f"Foxglove rate_hz must be > 0 (Hz of wall time), got {rate_hz!r}")
        self.scene = scene
        self.period_s = 1.0 / rate_hz
        self.clock = clock
        self._ctx = foxglove.Context()
        self._listener = _Subscribed()
        try:
            self.server = foxglove.start_server(
                name="mqs",
                host=host,
                port=port,
                context=self._ctx,
                server_listener=self._listener,
            )
        except RuntimeError as exc:  # the SDK's error for a port in use, say
            raise MqsError(
                f"Foxglove server: cannot listen on {host}:{port} ({exc}); choose another "
                "--foxglove-port (0: any free one)"
            ) from None
        self.host = host
        self.port = int(self.server.port)
        self._channels: dict[str, foxglove.Channel] = {}
        self._metrics = foxglove.Channel(
            topics.FOXGLOVE_METRICS, schema=METRICS_SCHEMA, context=self._ctx
        )
        self._last_s = -np.inf
        self.steps_sent = 0
        self.closed = False
        self._send(static_messages(scene), 0)

    @property
    def url(self) -> str:
        """The WebSocket address to open in Foxglove (Open connection → Foxglove WebSocket)."""
        return f"ws://{self.host}:{self.port}"

    def _send(self, messages: list[tuple[str, Any]], t_ns: int) -> None:
        for topic, msg in messages:
            ch = self._channels.get(topic)
            if ch is None:
                ch = foxglove.Channel(
                    topic, schema=msg.get_schema(), message_encoding="protobuf", context=self._ctx
                )
                self._channels[topic] = ch
            ch.log(msg.encode(), log_time=t_ns)

    def due(self) -> bool:
        """Whether a step given now would be sent (`1 / rate_hz` since the last one): callers
        ask before they gather a step, so that the steps skipped cost next to nothing."""
        return self.clock() - self._last_s >= self.period_s

    def on_step(self, data: Any) -> None:
        """A step of the in-process engine (a `RunObserver`)."""
        if self.due():
            self.add(**data.view_fields())

    def add(
        self,
        *,
        step: int,
        t_s: float,
        pos_true_m: np.ndarray,
        desired_m: np.ndarray,
        pos_est_m: np.ndarray,
        rotor_speed_rad_s: np.ndarray,
        euler_rad: np.ndarray,
        pos_var_m2: np.ndarray,
    ) -> None:
        """One step from any source, as `gcs.viz.live.LiveView.add` takes it; sent only when
        `1 / rate_hz` of wall time has passed since the last one sent."""
        if self.closed:
            raise MqsError("the Foxglove server is closed; it cannot take more steps")
        if not self.due():
            return
        self._last_s = self.clock()
        t_ns = int(round(t_s * 1e9))
        if self._listener.due.is_set():
            self._listener.due.clear()
            self._send(static_messages(self.scene, t_ns), t_ns)
        self._send(truth_messages(self.scene, t_ns, pos_true_m, desired_m, euler_rad), t_ns)
        self._send(estimate_messages(t_ns, pos_est_m, pos_var_m2), t_ns)
        sep = min_separation_m(pos_true_m)
        rec = metrics_record(
            self.scene, step, t_s, pos_true_m, desired_m, pos_est_m, rotor_speed_rad_s, sep
        )
        self._metrics.log(rec, log_time=t_ns)
        self.steps_sent += 1

    def close(self) -> None:
        """Stop the server; idempotent."""
        if self.closed:
            return
        self.closed = True
        self.server.stop()

    def __enter__(self) -> FoxgloveLive:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def add_foxglove_args(p: Any) -> None:
    """`--foxglove` and `--foxglove-port` for a run command (argparse parser or group)."""

    def port_or_any(text: str) -> int:
        return 0 if text.strip() == "0" else tcp_port(text)

    from gcs.viz.cli import tcp_port

    p.add_argument(
        "--foxglove",
        action="store_true",
        help="serve the run live to the Foxglove app (WebSocket; docs/foxglove.md)",
    )
    p.add_argument(
        "--foxglove-port",
        type=port_or_any,
        default=DEFAULT_PORT,
        metavar="PORT",
        help=f"Foxglove WebSocket port ({DEFAULT_PORT}; 0: any free one, printed)",
    )


def foxglove_from_args(args: Any, scenario: Any, trajectory: Any) -> FoxgloveLive | None:
    """The live Foxglove server of `--foxglove`, its address printed on stderr; or None."""
    if not getattr(args, "foxglove", False):
        return None
    import sys

    from gcs.foxglove.scene import foxglove_scene

    live = FoxgloveLive(foxglove_scene(scenario, trajectory), port=args.foxglove_port)
    print(
        f"Foxglove: {live.url} (in the Foxglove app: Open connection → Foxglove WebSocket; "
        "layout: docs/foxglove.md)",
        file=sys.stderr,
        flush=True,
    )
    return live


def foxglove_args(args: Any) -> list[str]:
    """The `mqs gcs` options that pass `mqs run --foxglove` on to the SITL's fusion center."""
    if not getattr(args, "foxglove", False):
        return []
    return ["--foxglove", "--foxglove-port", str(args.foxglove_port)]
