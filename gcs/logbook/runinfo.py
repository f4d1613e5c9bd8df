"""Run metadata for the log: scenario, seed, versions, command line; never the signing key."""

from __future__ import annotations

import hashlib
import sys
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version

RUN_METADATA_NAME = "mqs.run"
SCENARIO_ATTACHMENT = "scenario.toml"

_PACKAGES = ("mqs", "numpy", "scipy", "pymavlink", "mcap", "rerun-sdk")


def key_fingerprint(key: bytes) -> str:
    """A non-reversible fingerprint of a MAVLink signing key: `sha256:` + 16 hex digits."""
    return "sha256:" + hashlib.sha256(bytes(key)).hexdigest()[:16]


def package_versions(packages: tuple[str, ...] = _PACKAGES) -> dict[str, str]:
    """Installed versions of the packages a run depends on (`absent` if not installed)."""
    out = {"python": sys.version.split()[0]}
    for name in packages:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "absent"
    return out


@dataclass(frozen=True)
class RunInfo:
    """What identifies a run. The signing key itself is not a field: pass its fingerprint."""

    scenario_name: str
    scenario_text: str
    seed: int
    argv: tuple[str, ...] = ()
    engine: str = ""
    signing_key_fingerprint: str = ""
    versions: dict[str, str] = field(default_factory=package_versions)

    def as_metadata(self) -> dict[str, str]:
        """The MCAP Metadata record's string map (the scenario text goes in an attachment)."""
        meta = {
            "scenario_name": self.scenario_name,
            "seed": str(self.seed),
            "argv": " ".join(self.argv),
            "engine": self.engine,
            "signing_key_fingerprint": self.signing_key_fingerprint,
        }
        meta.update({f"version.{k}": v for k, v in self.versions.items()})
        return meta
