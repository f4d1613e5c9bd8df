"""MAVLink 2 signing keys: per-run generation, file and environment loading, fingerprints.

The 32-byte secret never appears in a repr, a log or an error message; only its SHA-256
fingerprint does. ``from_passphrase`` derives the key as SHA-256 of the passphrase, the same
rule as MAVProxy's ``signing setup <passphrase>``, so a third-party station can join a run.
:class:`ReplayGuard` tells a network's duplicates and reordering from replays.
"""

from __future__ import annotations

import hashlib
import os
import secrets
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from mavwire.errors import SigningKeyError

KEY_LEN = 32
DEFAULT_ENV_VAR = "MQS_SIGNING_KEY"


@dataclass(frozen=True)
class SigningKey:
    """A MAVLink 2 secret key (32 bytes). repr and str show only the fingerprint."""

    secret: bytes = field(repr=False)

    def __post_init__(self) -> None:
        if not isinstance(self.secret, bytes) or len(self.secret) != KEY_LEN:
            n = len(self.secret) if isinstance(self.secret, bytes | bytearray) else "?"
            raise SigningKeyError(f"a MAVLink signing key is exactly {KEY_LEN} bytes, got {n}")

    @classmethod
    def generate(cls) -> SigningKey:
        """A fresh per-run key from the OS's cryptographic random source."""
        return cls(secrets.token_bytes(KEY_LEN))

    @classmethod
    def from_hex(cls, text: str) -> SigningKey:
        """Parse 64 hexadecimal characters (surrounding whitespace ignored)."""
        t = text.strip()
        try:
            raw = bytes.fromhex(t)
        except ValueError:
            raw = b""
        if len(raw) != KEY_LEN:
            raise SigningKeyError(
                f"a signing key in text form is {2 * KEY_LEN} hex characters, got {len(t)} "
                "characters that do not decode to 32 bytes"
            )
        return cls(raw)

    @classmethod
    def from_passphrase(cls, passphrase: str) -> SigningKey:
        """SHA-256 of the UTF-8 passphrase (MAVProxy's rule)."""
        if not passphrase:
            raise SigningKeyError("a signing passphrase must not be empty")
        return cls(hashlib.sha256(passphrase.encode("utf-8")).digest())

    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> SigningKey:
        """Read a key file: 64 hex characters, or exactly 32 raw bytes."""
        p = Path(path)
        try:
            data = p.read_bytes()
        except OSError as e:
            raise SigningKeyError(f"cannot read signing key file {p}: {e.strerror}") from e
        if len(data) == KEY_LEN:
            return cls(data)
        try:
            return cls.from_hex(data.decode("ascii"))
        except (UnicodeDecodeError, SigningKeyError) as e:
            raise SigningKeyError(
                f"signing key file {p} holds neither 32 raw bytes nor 64 hex characters"
            ) from e

    @classmethod
    def from_env(
        cls, var: str = DEFAULT_ENV_VAR, environ: dict[str, str] | None = None
    ) -> SigningKey:
        """Read 64 hex characters from environment variable ``var``."""
        env = os.environ if environ is None else environ
        if var not in env:
            raise SigningKeyError(f"environment variable {var} is not set")
        try:
            return cls.from_hex(env[var])
        except SigningKeyError as e:
            raise SigningKeyError(f"environment variable {var}: {e}") from e

    def to_hex(self) -> str:
        """The secret as 64 hex characters, to hand to child processes. Never log it."""
        return self.secret.hex()

    def write(self, path: str | os.PathLike[str]) -> None:
        """Write the key as hex to ``path``, readable by the owner only (mode 0600)."""
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(self.to_hex() + "\n")

    @property
    def fingerprint(self) -> str:
        """First 16 hex characters of SHA-256(secret): safe to log, identifies the key."""
        return hashlib.sha256(self.secret).hexdigest()[:16]

    def __str__(self) -> str:
        return f"SigningKey(fingerprint={self.fingerprint})"

    def __repr__(self) -> str:
        return str(self)


# --- replay protection with a reordering window -------------------------------------------

#: how far (in signing timestamps; a sender advances ≥ 1 per frame) behind a stream's newest
#: frame a frame never seen before is still accepted, as reordered by the network
REORDER_WINDOW = 256
#: a byte-identical copy of an accepted frame that arrives within this many wall seconds of it
#: is a network duplicate; later, it is a replay
DUPLICATE_WINDOW_S = 1.0

ACCEPTED = "accepted"
REORDERED = "reordered"
DUPLICATE = "duplicate"
REPLAYED = "replayed"


class ReplayGuard:
    """Per-stream anti-replay over authentic (signature-checked) frames, with a sliding window
    as IPsec's (RFC 4303 §3.4.3) instead of MAVLink's strict "timestamp must increase".

    ``check`` classifies one frame of stream ``stream`` (link id, sysid, compid):

    - ``accepted``: newer than the stream's newest (or the first of a new stream that is at
      most ``new_stream_window`` older than the receiver's clock);
    - ``reordered`` (also delivered): older than the newest but inside ``window`` and never
      seen: the network reordered it;
    - ``duplicate`` (dropped): a byte-identical copy (same timestamp and signature) of a frame
      accepted less than ``duplicate_window_s`` ago: the network duplicated it;
    - ``replayed`` (dropped): a seen frame again after that, or older than the window.

    A frame that is never delivered can be injected by a recorder within the window: it is
    still genuine and delivered once, and step-stamped receivers drop what is stale.
    """

    def __init__(
        self,
        *,
        window: int = REORDER_WINDOW,
        duplicate_window_s: float = DUPLICATE_WINDOW_S,
        new_stream_window: int = 6000 * 1000,
        time_fn: Callable[[], float] = time.monotonic,
    ) -> None:
        self.window = window
        self.duplicate_window_s = duplicate_window_s
        self.new_stream_window = new_stream_window
        self._time = time_fn
        self._newest: dict[tuple, int] = {}
        self._seen: dict[tuple, dict[int, tuple[bytes, float]]] = {}

    def newest(self, stream: tuple) -> int | None:
        """The newest timestamp accepted on ``stream`` (None: a stream not seen yet)."""
        return self._newest.get(stream)

    def check(self, stream: tuple, timestamp: int, signature: bytes, receiver_ts: int) -> str:
        """Classify one authentic frame (see the class); records what it delivers."""
        newest = self._newest.get(stream)
        now = self._time()
        if newest is None:
            if timestamp + self.new_stream_window < receiver_ts:
                return REPLAYED
            self._newest[stream] = timestamp
            self._seen[stream] = {timestamp: (signature, now)}
            return ACCEPTED
        seen = self._seen[stream]
        if timestamp > newest:
            self._newest[stream] = timestamp
            seen[timestamp] = (signature, now)
            if len(seen) > 2 * self.window:  # forget what fell out of the window
                floor = timestamp - self.window
                self._seen[stream] = {t: v for t, v in seen.items() if t > floor}
            return ACCEPTED
        if timestamp <= newest - self.window:  # behind the window: whether seen or not
            return REPLAYED
        first = seen.get(timestamp)
        if first is not None:
            same = first[0] == signature
            return DUPLICATE if same and now - first[1] <= self.duplicate_window_s else REPLAYED
        seen[timestamp] = (signature, now)
        return REORDERED

    def accept_run(self, stream: tuple, timestamps: list[int], signatures: list[bytes]) -> bool:
        """Record a run of frames of one known ``stream`` (a datagram's frames, in order) when
        :meth:`check` would accept every one in turn without forgetting anything: each newer
        than the last, the window not yet full. False (nothing recorded): check them one by
        one."""
        newest = self._newest.get(stream)
        if newest is None:
            return False
        seen = self._seen[stream]
        if len(seen) + len(timestamps) > 2 * self.window:
            return False
        for t in timestamps:
            if t <= newest:
                return False
            newest = t
        now = self._time()
        for t, sig in zip(timestamps, signatures, strict=True):
            seen[t] = (sig, now)
        self._newest[stream] = timestamps[-1]
        return True
