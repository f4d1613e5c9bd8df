"""Sizes mqs refuses beyond, so that a typo (``--T 1e12``) is one line and status 2 instead
of an overflow or a terabyte allocation. A run keeps every step's arrays (the in-process
engine's series, the SITL's truth and estimates), so its length bounds its memory.
"""

from __future__ import annotations

#: longest total time (trajectory plus settling) of one run or T* search: one day of sim time,
#: 8.64 million steps at the default 10 ms; at N = 8 a run's arrays then take ~13 GB
MAX_TOTAL_TIME_S = 86_400.0

#: largest scenario file read (bytes): a generated 4096-agent scenario is ~0.4 MB
MAX_SCENARIO_BYTES = 1 << 20
#: most obstacles in a scenario: each is tested against every A* grid cell and every step's
#: safety check
MAX_OBSTACLES = 1000
