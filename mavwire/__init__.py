"""The wire: MAVLink dialect, generated bindings, codec, endpoints, signing, lockstep clock.

Modules (import the one you need; ``codec`` pulls in the generated bindings):

- ``domain``: frozen SI/ENU types that cross the wire (measurements, setpoints, estimates,
  truth, ticks, commands).
- ``codec``: ``encode_*`` / ``decode_*`` between those types and pymavlink messages; the only
  place with NED, mm and cdeg; ``to_wire_precision`` for the in-process engine.
- ``frames``: ENU/NED, FLU/FRD, Euler angles, geodetic origin.
- ``endpoint``: non-blocking UDP socket. ``link``: MAVLink 2 identity over an endpoint, one
  datagram per bundle, signing, per-peer counters. ``signing``: keys and fingerprints.
- ``inbox``: decode a received batch, pairing companion frames.
- ``clock``: lockstep and real-time clocks. ``errors``: ``WireError`` and subclasses.
- ``dialect/mqs.xml`` and ``generated/mqs.py`` (``python -m mavwire.dialect.regenerate``).

See docs/wire.md.
"""
