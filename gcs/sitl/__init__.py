"""Multi-process SITL: the fusion-center process, the launcher, their CLI."""
