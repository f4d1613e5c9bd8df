"""Embedded scenario files; `default.toml` runs when no scenario is given (`mqs scenario show`)."""
