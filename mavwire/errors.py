"""Typed errors of the wire package; every one is a ValueError."""


class WireError(ValueError):
    """Base of every error raised by mavwire."""


class DecodeError(WireError):
    """A received frame holds a value the codec cannot accept (NaN, inf, absurd, inconsistent)."""


class EncodeError(WireError):
    """A domain object cannot be put on the wire (out of the wire type's range, bad shape)."""


class UnsupportedError(WireError):
    """A well-formed frame asks for something mqs does not implement (frame, command, bit)."""


class SigningKeyError(WireError):
    """A signing key is missing or malformed (must be 32 bytes)."""


class ClockError(WireError):
    """A clock was given an invalid step, time or rate."""
