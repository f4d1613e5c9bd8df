"""Topic names of the MCAP log, in one place.

Raw MAVLink frames live on `/mavlink/<dir>/<sysid>/<MSG_NAME>` (message encoding `mavlink2`,
no schema, the frame's bytes as data, bit-exact), their decoded fields on
`/decoded/<dir>/<sysid>/<MSG_NAME>` (JSON with a generated JSON schema). `<dir>` is `in` for
frames the fusion center received and `out` for frames it sent; `<sysid>` is the MAVLink system
id of the vehicle at the other end (= agent id, conventions.md). Everything else is JSON on a
fixed topic; ground truth has its own prefix `/truth/` so an evaluator can drop it in one go.
Inbound topics hold only the frames the fusion center's link admitted: what it refused
(unsigned, replayed, forged, garbage, ...) is on `/link/rejected` with its sender's address.
"""

from __future__ import annotations

import re
from enum import Enum

from gcs.errors import LogError

FORMAT_VERSION = 2
"""The log format's version, written in every log's `mqs.log` metadata (key `format`) and checked
by every reader (`open_log`). Bump it whenever a channel changes meaning (a topic, its encoding,
or a field's name, unit or frame), so that an older mqs refuses a newer log instead of
misreading it."""

RAW_ENCODING = "mavlink2"
JSON_ENCODING = "json"
JSONSCHEMA_ENCODING = "jsonschema"

ESTIMATE = "/fc/estimate"
DESIRED = "/fc/desired"
SAFETY = "/safety"
SAFETY_STEP = "/safety/step"
PLAN = "/plan"
# Foxglove's 3D panel and plots (gcs.foxglove.scene): SDK messages, protobuf
FOXGLOVE_PREFIX = "/foxglove/"
FOXGLOVE_AGENTS = "/foxglove/agents"  # SceneUpdate: true positions, labelled by role
FOXGLOVE_ESTIMATE = "/foxglove/estimate"  # SceneUpdate: estimates as 2σ ellipsoids
FOXGLOVE_DESIRED = "/foxglove/desired"  # SceneUpdate: δ-spheres, the leaders' triangle
FOXGLOVE_TF = "/foxglove/tf"  # FrameTransforms: world → ned, world → agent<id>
FOXGLOVE_POSES_TRUE = "/foxglove/poses/true"  # PosesInFrame
FOXGLOVE_POSES_ESTIMATE = "/foxglove/poses/estimate"  # PosesInFrame
FOXGLOVE_OBSTACLES = "/foxglove/obstacles"  # SceneUpdate, once
FOXGLOVE_PLAN = "/foxglove/plan"  # SceneUpdate, once: leaders' planned paths, Γ_j
FOXGLOVE_METRICS = "/foxglove/metrics"  # JSON: what the layout plots
PROTOBUF_ENCODING = "protobuf"
TRUTH_PREFIX = "/truth/"
TRUTH_SWARM = "/truth/swarm"
LINK_STATS = "/link/stats"
REJECTED = "/link/rejected"  # datagrams the fusion center's link refused frames of, and why
RUN_RESULT = "/run/result"
RAW_PREFIX = "/mavlink/"
DECODED_PREFIX = "/decoded/"

_MSG_NAME = re.compile(r"^[A-Z][A-Z0-9_]*$")


class Direction(Enum):
    """Which way a frame crossed the fusion center's boundary."""

    IN = "in"
    OUT = "out"


def _check_frame_key(direction: Direction, sysid: int, msg_name: str) -> None:
    if not isinstance(direction, Direction):
        raise LogError(f"frame direction {direction!r} is not a Direction (IN or OUT)")
    if not isinstance(sysid, int) or isinstance(sysid, bool) or not 0 <= sysid <= 255:
        raise LogError(f"frame sysid {sysid!r} is not a MAVLink system id 0..255")
    if not isinstance(msg_name, str) or not _MSG_NAME.match(msg_name):
        raise LogError(
            f"frame msg_name {msg_name!r} is not a MAVLink message name (upper case, e.g. "
            "'LOCAL_POSITION_NED')"
        )


def raw_topic(direction: Direction, sysid: int, msg_name: str) -> str:
    """Topic of the raw frames of one message type from/to one vehicle."""
    _check_frame_key(direction, sysid, msg_name)
    return f"{RAW_PREFIX}{direction.value}/{sysid}/{msg_name}"


def decoded_topic(direction: Direction, sysid: int, msg_name: str) -> str:
    """Topic of the decoded (JSON) fields of one message type from/to one vehicle."""
    _check_frame_key(direction, sysid, msg_name)
    return f"{DECODED_PREFIX}{direction.value}/{sysid}/{msg_name}"


def truth_topic(agent_id: int) -> str:
    """Topic of one vehicle's ground truth (agent id = index + 1, conventions.md)."""
    if not isinstance(agent_id, int) or isinstance(agent_id, bool) or agent_id < 1:
        raise LogError(f"truth agent_id {agent_id!r} is not an agent id (1, 2, ...)")
    return f"{TRUTH_PREFIX}{agent_id}"


def parse_raw_topic(topic: str) -> tuple[Direction, int, str] | None:
    """(direction, sysid, msg_name) of a raw-frame topic, or None for any other topic."""
    if not topic.startswith(RAW_PREFIX):
        return None
    parts = topic[len(RAW_PREFIX) :].split("/")
    if len(parts) != 3 or parts[0] not in ("in", "out") or not parts[1].isdigit():
        return None
    return Direction(parts[0]), int(parts[1]), parts[2]


def datagram_topic(direction: Direction, sysid: int) -> str:
    """Topic of whole datagrams from/to one vehicle: `/mavlink/<dir>/<sysid>` (each message is
    one datagram, its frames concatenated bit-exact; the frames' names are in their headers)."""
    _check_frame_key(direction, sysid, "DATAGRAM")
    return f"{RAW_PREFIX}{direction.value}/{sysid}"


def parse_datagram_topic(topic: str) -> tuple[Direction, int] | None:
    """(direction, sysid) of a datagram topic, or None for any other topic."""
    if not topic.startswith(RAW_PREFIX):
        return None
    parts = topic[len(RAW_PREFIX) :].split("/")
    if len(parts) != 2 or parts[0] not in ("in", "out") or not parts[1].isdigit():
        return None
    return Direction(parts[0]), int(parts[1])
