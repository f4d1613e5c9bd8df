"""The wire: MAVLink dialect, generated bindings, codec, endpoints, signing, lockstep clock."""
