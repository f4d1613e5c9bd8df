"""Campaigns: a grid of scenario overrides × seeds, on local cores or a Dask cluster
(`mqs sweep SPEC`; `spec` the SPEC file, `tasks` one run, `runner` where they run)."""
