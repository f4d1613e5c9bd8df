"""SHA-256 callable from compiled code: OpenSSL's ``SHA256_Init`` / ``SHA256_Update`` /
``SHA256_Final``, from the libcrypto that Python's hashlib loaded, so that the frame kernels
sign and check MAVLink 2 signatures without one Python call per frame.

The compiled code calls the symbols ``mqs_sha256_init`` / ``_update`` / ``_final`` by name
(``intrinsic`` calls: nothing process-specific is baked into numba's on-disk cache); importing
this module binds those names in llvmlite's symbol table to OpenSSL's functions. Where that
libcrypto cannot be found (no ``/proc/self/maps``, an OpenSSL linked into ``_hashlib``
statically) or does not hash as hashlib does, they are bound to ctypes callbacks into hashlib
instead: slower, the same digests. ``NATIVE`` says which; ``tests/test_wire_native_sha256.py``
holds both to hashlib's digests.
"""

from __future__ import annotations

import ctypes
import hashlib
from pathlib import Path

import llvmlite.binding as ll
import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

try:
    import _hashlib  # noqa: F401  (maps the libcrypto hashlib uses)
except ImportError:  # a Python without OpenSSL: hashlib's own SHA-256, through the callbacks
    pass

CTX_BYTES = 256  # room for OpenSSL's SHA256_CTX (112 bytes)
_P = ctypes.c_void_p
#: symbol name → (ctypes prototype, OpenSSL function)
_FUNCTIONS = {
    "mqs_sha256_init": (ctypes.CFUNCTYPE(ctypes.c_int, _P), "SHA256_Init"),
    "mqs_sha256_update": (ctypes.CFUNCTYPE(ctypes.c_int, _P, _P, ctypes.c_size_t), "SHA256_Update"),
    "mqs_sha256_final": (ctypes.CFUNCTYPE(ctypes.c_int, _P, _P), "SHA256_Final"),
}


def _loaded_libcrypto() -> Path | None:
    """The libcrypto shared object this process has mapped (hashlib's), if any."""
    try:
        with open("/proc/self/maps") as maps:
            for line in maps:
                path = line.rsplit(" ", 1)[-1].strip()
                if "libcrypto" in Path(path).name:
                    return Path(path)
    except OSError:
        pass
    return None


_RUNNING: dict[int, object] = {}  # the callbacks' hashes in progress, by context address


def _init(ctx: int) -> int:
    _RUNNING[ctx] = hashlib.sha256()
    return 1


def _update(ctx: int, data: int, n: int) -> int:
    _RUNNING[ctx].update(ctypes.string_at(data, n))
    return 1


def _final(md: int, ctx: int) -> int:
    ctypes.memmove(md, _RUNNING.pop(ctx).digest(), 32)
    return 1


def _openssl() -> dict[str, object] | None:
    """OpenSSL's three functions, if hashlib's libcrypto has them and they hash as it does."""
    path = _loaded_libcrypto()
    if path is None:
        return None
    try:
        lib = ctypes.CDLL(str(path))
        fns = {name: proto((fn, lib)) for name, (proto, fn) in _FUNCTIONS.items()}
    except (OSError, AttributeError):
        return None
    ctx, md = ctypes.create_string_buffer(CTX_BYTES), ctypes.create_string_buffer(32)
    fns["mqs_sha256_init"](ctx)
    fns["mqs_sha256_update"](ctx, b"abc", 3)
    fns["mqs_sha256_final"](md, ctx)
    return fns if md.raw == hashlib.sha256(b"abc").digest() else None


def bind(fns: dict[str, object]) -> None:
    """Point the compiled code's symbols at ``fns`` (code compiled from now on links to them)."""
    for name, fn in fns.items():
        ll.add_symbol(name, ctypes.cast(fn, ctypes.c_void_p).value)


def callbacks() -> dict[str, object]:
    """The hashlib stand-ins, as ctypes callbacks (keep them alive while they are bound)."""
    py = {"mqs_sha256_init": _init, "mqs_sha256_update": _update, "mqs_sha256_final": _final}
    return {name: _FUNCTIONS[name][0](fn) for name, fn in py.items()}


_found = _openssl()
NATIVE = _found is not None
BOUND = _found if _found is not None else callbacks()  # kept alive for the process's life
bind(BOUND)


def _caller(symbol: str, n_args: int):
    def codegen(context, builder, signature, args):
        i64 = ir.IntType(64)
        fnty = ir.FunctionType(ir.IntType(32), [i64] * n_args)
        fn = cgutils.get_or_insert_function(builder.module, fnty, symbol)
        return builder.call(fn, list(args))

    return codegen


@intrinsic
def _sha_init(typingctx, ctx):  # pragma: no cover - compiled
    return types.int32(types.uintp), _caller("mqs_sha256_init", 1)


@intrinsic
def _sha_update(typingctx, ctx, data, n):  # pragma: no cover - compiled
    return types.int32(types.uintp, types.uintp, types.int64), _caller("mqs_sha256_update", 3)


@intrinsic
def _sha_final(typingctx, md, ctx):  # pragma: no cover - compiled
    return types.int32(types.uintp, types.uintp), _caller("mqs_sha256_final", 2)


@njit(cache=True)
def sha256_two(a, b, ctx, digest):  # pragma: no cover - compiled
    """SHA-256 of the bytes of ``a`` then ``b`` (contiguous uint8 arrays, e.g. a key and a
    frame) into ``digest`` (32 bytes), with ``ctx`` (CTX_BYTES bytes) as scratch."""
    _sha_init(ctx.ctypes.data)
    _sha_update(ctx.ctypes.data, a.ctypes.data, a.size)
    _sha_update(ctx.ctypes.data, b.ctypes.data, b.size)
    _sha_final(digest.ctypes.data, ctx.ctypes.data)


def new_ctx() -> np.ndarray:
    """Scratch for :func:`sha256_two`."""
    return np.zeros(CTX_BYTES, dtype=np.uint8)
