"""mavwire.native_sha256: compiled code's SHA-256 (OpenSSL's, or the hashlib callbacks where
that libcrypto is not found) gives hashlib's digests, and a key of the wrong size is refused."""

import hashlib

import numpy as np
import pytest
from numba import njit

from mavwire import frame_kernels as fk
from mavwire import native_sha256 as ns

SIZES = [0, 1, 55, 56, 63, 64, 65, 119, 120, 300, 4096]  # around SHA-256's 64-byte blocks


def _digests(seed: int) -> tuple[list[bytes], list[bytes]]:
    @njit  # compiled now (not cached): it links to the symbols' current binding
    def digest_of(a, b, ctx, out):
        ns.sha256_two(a, b, ctx, out)

    rng = np.random.default_rng(seed)
    got, want = [], []
    for n in SIZES:
        a = rng.integers(0, 256, 32, dtype=np.uint8)
        b = rng.integers(0, 256, n + 7, dtype=np.uint8)[7:]  # a view at an offset, as frames are
        out = np.zeros(32, dtype=np.uint8)
        digest_of(a, b, ns.new_ctx(), out)
        got.append(out.tobytes())
        want.append(hashlib.sha256(a.tobytes() + b.tobytes()).digest())
    return got, want


def test_compiled_sha256_equals_hashlib() -> None:
    got, want = _digests(seed=3)
    assert got == want


def test_the_hashlib_callbacks_give_the_same_digests() -> None:
    calls = []
    real_update = ns._update

    def counted(ctx: int, data: int, n: int) -> int:
        calls.append(n)
        return real_update(ctx, data, n)

    ns._update = counted
    try:
        ns.bind(stand_ins := ns.callbacks())
        got, want = _digests(seed=4)
    finally:  # back to what the process bound at import
        ns._update = real_update
        ns.bind(ns.BOUND)
    del stand_ins
    assert calls == [n for size in SIZES for n in (32, size)] and got == want


def test_a_signing_key_must_be_32_bytes() -> None:
    ids = np.zeros(1, dtype=np.int64)  # HEARTBEAT
    payload = np.zeros(9, dtype=np.uint8)
    with pytest.raises(ValueError, match="32 bytes, got 5"):
        fk.build(payload, np.array([0, 9], dtype=np.int64), ids, 0, 1, 1, b"short")
