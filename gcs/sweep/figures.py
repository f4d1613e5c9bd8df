"""A campaign's figures, from its results CSV (PNG, Agg canvas, never a window):

- `success_vs_t.png` (T swept): the fraction of seeds safe at each T, with its two-sided
  Clopper–Pearson interval (confidence 0.95), one line per value of the other swept keys;
- `tstar_vs_agents.png` (N swept, T searched): every seed's T*, and their mean, against N;
- `errors_vs_<key>.png` (every swept key): max tracking error and RMS estimation error
  against it, the mean over seeds with their range, δ drawn where it applies.
"""

from __future__ import annotations

import csv
import itertools
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from gcs.robust_tstar import lower_bound, upper_bound
from gcs.sweep.spec import Campaign
from gcs.viz.errors import VizError

CONFIDENCE = 0.95  # of each two-sided interval (each one-sided bound at 0.975)


def _rows(path: Path) -> list[dict]:
    with path.open(newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def _num(row: dict, key: str) -> float:
    v = row.get(key, "")
    return float(v) if v not in ("", None) else float("nan")


def _figure() -> Figure:
    fig = Figure(figsize=(7.0, 4.5), dpi=120, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _others(campaign: Campaign, key: str) -> list[str]:
    return [k for k in campaign.swept() if k != key]


def _label(keys: list[str], values: tuple) -> str:
    return ", ".join(f"{k} = {v:g}" for k, v in zip(keys, values, strict=True)) or "all"


def write_figures(campaign: Campaign, results: Path, out_dir: Path, delta_m: float) -> list[Path]:
    """The campaign's figures from `results` into `out_dir`; the files written."""
    every = _rows(results)  # a task that could not be flown counts as not safe
    rows = [r for r in every if not r["error"]]  # the others have figures to plot
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise VizError(f"{out_dir}: cannot write the figures there: {exc.strerror}") from None
    written: list[Path] = []
    swept = campaign.swept()
    one_sided = 1.0 - (1.0 - CONFIDENCE) / 2.0
    if "total_time_s" in swept:
        fig = _figure()
        ax = fig.add_subplot()
        rest = _others(campaign, "total_time_s")
        for combo in _combos(every, rest):
            sel = [
                r for r in every if all(_num(r, k) == v for k, v in zip(rest, combo, strict=True))
            ]
            ts = sorted({_num(r, "total_time_s") for r in sel})
            rate, lo, hi = [], [], []
            for t in ts:
                at = [r for r in sel if _num(r, "total_time_s") == t]
                ok = sum(r["feasible"] == "True" for r in at)
                rate.append(ok / len(at))
                lo.append(lower_bound(ok, len(at), one_sided))
                hi.append(upper_bound(ok, len(at), one_sided))
            line = ax.plot(ts, rate, marker="o", label=_label(rest, combo))[0]
            ax.fill_between(ts, lo, hi, color=line.get_color(), alpha=0.2)
        ax.set_xlabel("total time T (s)")
        ax.set_ylabel("fraction of seeds safe")
        ax.set_ylim(-0.02, 1.02)
        ax.set_title(f"success rate vs T, {CONFIDENCE:.0%} Clopper–Pearson intervals")
        ax.legend(fontsize=8)
        written.append(_save(fig, out_dir / "success_vs_t.png"))
    if "agents" in swept and "total_time_s" not in dict(campaign.grid):
        fig = _figure()
        ax = fig.add_subplot()
        ns = sorted({_num(r, "agents") for r in rows})
        for n in ns:
            t = [_num(r, "total_time_flown_s") for r in rows if _num(r, "agents") == n]
            ax.scatter([n] * len(t), t, color="0.6", s=10)
        ax.plot(ns, [np.nanmean([_num(r, "total_time_flown_s") for r in rows
                                 if _num(r, "agents") == n]) for n in ns],
                marker="o", color="tab:blue", label="mean over seeds")  # fmt: skip
        ax.set_xlabel("agents N")
        ax.set_ylabel("T* (s)")
        ax.set_title("T* vs N (each seed's search in grey)")
        ax.legend(fontsize=8)
        written.append(_save(fig, out_dir / "tstar_vs_agents.png"))
    for key in swept:
        fig = _figure()
        axes = fig.subplots(1, 2)
        rest = _others(campaign, key)
        for combo in _combos(rows, rest):
            sel = [
                r for r in rows if all(_num(r, k) == v for k, v in zip(rest, combo, strict=True))
            ]
            xs = sorted({_num(r, key) for r in sel})
            for ax, col in zip(
                axes, ("max_tracking_error_m", "rms_estimation_error_m"), strict=True
            ):
                ys = [[_num(r, col) for r in sel if _num(r, key) == x] for x in xs]
                mean = [np.nanmean(y) for y in ys]
                line = ax.plot(xs, mean, marker="o", label=_label(rest, combo))[0]
                ax.fill_between(xs, [np.nanmin(y) for y in ys], [np.nanmax(y) for y in ys],
                                color=line.get_color(), alpha=0.2)  # fmt: skip
        if "safety.delta_m" not in swept:  # else each line has its own δ
            axes[0].axhline(delta_m, color="tab:green", ls="--", label=f"δ = {delta_m:g} m")
        axes[0].set_ylabel("max tracking error (m)")
        axes[1].set_ylabel("RMS estimation error (m)")
        for ax in axes:
            ax.set_xlabel(key)
        axes[0].legend(fontsize=7)
        fig.suptitle(f"errors vs {key}: mean over seeds, their range shaded")
        written.append(_save(fig, out_dir / f"errors_vs_{key.replace('.', '_')}.png"))
    return written


def _combos(rows: list[dict], keys: list[str]) -> list[tuple]:
    values = [sorted({_num(r, k) for r in rows}) for k in keys]
    return list(itertools.product(*values))


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path)
    return path
