"""Benchmark of the fusion-center filter: time per step (predict + update) by form and N.

Rows, per N: a naive dense 12N numpy Kalman filter (the baseline, written here from the
textbook), filterpy's KalmanFilter on the same matrices (skipped when filterpy is absent),
and the estimator's three forms: ``full`` (the paper's 12N recursion), ``axis`` (the default,
exact time-varying) and ``steady`` (fixed Riccati gain). Figures are medians over repeated
steps, with ratios against the naive filter measured in the same process. The one-off cost of
the steady-state gain (Riccati solve) is reported separately.

    .venv/bin/python bench/bench_estimator.py            # N = 8 and 128
    .venv/bin/python bench/bench_estimator.py --large    # also N = 1024 (steady, minutes)

BLAS threads: OpenBLAS threading on small matrices is slow, and catastrophic when the two
cores are shared, so this script pins one thread unless ``--threads`` says otherwise (the
variable must be set before numpy is imported).
"""

import argparse
import os
import sys

_parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
_parser.add_argument("--sizes", default="8,128", help="comma-separated N values")
_parser.add_argument("--large", action="store_true", help="add N = 1024 (steady form only)")
_parser.add_argument("--threads", type=int, default=1, help="BLAS threads (default 1)")
ARGS = _parser.parse_args()
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = str(ARGS.threads)

import time  # noqa: E402

import numpy as np  # noqa: E402

from estimator.filters import make_filter  # noqa: E402
from estimator.formation import build_formation  # noqa: E402
from estimator.gains import OuterLoopGains  # noqa: E402
from estimator.graph import build_graph  # noqa: E402
from estimator.kalman import FilterSettings  # noqa: E402
from estimator.layout import lead_to_full, measurements_to_full  # noqa: E402
from estimator.network import build_network, discretise  # noqa: E402
from estimator.riccati import steady_state_prior  # noqa: E402

try:
    from filterpy.kalman import KalmanFilter
except ImportError:  # filterpy is optional: its row is skipped
    KalmanFilter = None

DT_S = 0.01
SIGMA = 0.1
# Targets from the issue, in µs per step.
TARGETS_US = {
    (8, "axis"): 100.0,
    (8, "steady"): 10.0,
    (128, "axis"): 20e3,
    (128, "steady"): 500.0,
    (1024, "steady"): 20e3,
}


def scenario(n: int, seed: int = 0):
    """N agents: a leader triangle, followers at seeded random interior points, each
    measuring its 3 nearest lower-indexed agents (a chain to the leaders by construction)."""
    rng = np.random.default_rng(seed)
    side = 4.0 * np.sqrt(n)
    lead = np.array([[0.0, 0.0], [side, 0.0], [side / 2, side * np.sqrt(3) / 2]])
    w = rng.dirichlet(np.ones(3), size=n - 3) * 0.9 + 0.1 / 3
    ref = np.vstack([lead, w @ lead])
    sets = []
    for i in range(3, n):
        d = np.linalg.norm(ref[:i] - ref[i], axis=1)
        sets.append([int(j) for j in np.argsort(d, kind="stable")[:3]])
    model = build_network(build_formation(ref), build_graph(ref, sets), OuterLoopGains())
    return model, ref


def step_inputs(model, ref, rng):
    n, m0 = model.n_agents, model.graph.n_rows
    lead = np.zeros((3, 5, 3))
    lead[:2, 0, :] = ref[:3].T
    y = SIGMA * rng.standard_normal((3, 4, m0))
    y[:2, 0, :3] += ref[:3].T
    x0 = np.zeros((3, 4, n))
    x0[:2, 0, :] = ref.T
    return lead, y, x0


def time_per_step(fn, reps: int, budget_s: float = 3.0) -> float:
    """Median seconds per call, over at most ``reps`` calls or ~``budget_s`` seconds."""
    fn()  # warm-up (caches, first-touch)
    times = []
    t_end = time.perf_counter() + budget_s
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        if time.perf_counter() > t_end:
            break
    return float(np.median(times))


def naive_full(model, lead, y, x0):
    """Textbook dense 12N filter: the baseline every ratio is against."""
    disc_a = np.eye(model.a_sys.shape[0]) + model.a_sys * DT_S
    disc_b = model.b_sys * DT_S
    c = np.array(model.c_sys)
    q = SIGMA**2 * np.eye(disc_a.shape[0])
    r = SIGMA**2 * np.eye(c.shape[0])
    u, z = lead_to_full(lead), measurements_to_full(y)
    state = {"x": x0.transpose(1, 0, 2).reshape(-1).copy(), "P": SIGMA**2 * np.eye(len(q))}
    eye = np.eye(len(q))

    def step() -> None:
        x, p = state["x"], state["P"]
        x = disc_a @ x + disc_b @ u
        p = disc_a @ p @ disc_a.T + q
        k = p @ c.T @ np.linalg.inv(c @ p @ c.T + r)
        state["x"] = x + k @ (z - c @ x)
        state["P"] = (eye - k @ c) @ p

    return step


def filterpy_full(model, lead, y, x0):
    n12, m = model.a_sys.shape[0], model.c_sys.shape[0]
    kf = KalmanFilter(dim_x=n12, dim_z=m, dim_u=36)
    kf.F = np.eye(n12) + model.a_sys * DT_S
    kf.B = model.b_sys * DT_S
    kf.H = np.array(model.c_sys)
    kf.Q = SIGMA**2 * np.eye(n12)
    kf.R = SIGMA**2 * np.eye(m)
    kf.P = SIGMA**2 * np.eye(n12)
    kf.x = x0.transpose(1, 0, 2).reshape(-1).copy()
    u, z = lead_to_full(lead), measurements_to_full(y)

    def step() -> None:
        kf.predict(u=u)
        kf.update(z)

    return step


def ours(model, lead, y, x0, form: str, **kw):
    filt = make_filter(model, DT_S, FilterSettings(form=form), x0, **kw)
    return lambda: filt.step(lead, y)


def main() -> None:
    sizes = [int(s) for s in ARGS.sizes.split(",") if s]
    if ARGS.large:
        sizes.append(1024)
    rng = np.random.default_rng(1)
    print(f"BLAS threads: {ARGS.threads}; Δt = {DT_S} s; σ_q = σ_r = {SIGMA}; all 4 orders")
    rows = []
    for n in sizes:
        model, ref = scenario(n)
        lead, y, x0 = step_inputs(model, ref, rng)
        big = n > 256
        reps_small = 2000 if n <= 16 else 20
        cases = []
        if not big:
            cases.append(("naive 12N numpy", naive_full, {}, 3 if n > 64 else 300))
            if KalmanFilter is not None:
                cases.append(("filterpy 2 KalmanFilter", filterpy_full, {}, 2 if n > 64 else 300))
            cases.append(("estimator full", ours, {"form": "full"}, 3 if n > 64 else 300))
            cases.append(("estimator axis", ours, {"form": "axis"}, reps_small))
        # Steady: time the one-off Riccati solve, then the per-step cost.
        t0 = time.perf_counter()
        make_filter(model, DT_S, FilterSettings(form="steady"), x0)
        solve_s = time.perf_counter() - t0
        cases.append(("estimator steady", ours, {"form": "steady"}, 20000 if n <= 16 else 200))
        if n > 96:  # the large-N path: P⁺∞ applied in float32
            f32 = {"form": "steady", "gain_dtype": "float32"}
            cases.append(("estimator steady float32", ours, f32, 200))
        baseline = None
        for name, builder, kw, reps in cases:
            step = builder(model, lead, y, x0, **kw)
            sec = time_per_step(step, reps, budget_s=10.0 if n > 64 else 3.0)
            if name.startswith("naive"):
                baseline = sec
            form = name.split()[1] if name.startswith("estimator") else ""
            rows.append((n, name, sec, baseline, TARGETS_US.get((n, form))))
        print(f"N = {n}: steady-state gain solve (cached afterwards) {solve_s:.3g} s")
    print()
    print(f"{'N':>5}  {'filter':<26}{'µs/step':>12}  {'× faster than naive':>20}  target")
    for n, name, sec, base, target in rows:
        ratio = f"{base / sec:>20.1f}" if base else f"{'(no baseline)':>20}"
        tgt = (
            ""
            if target is None
            else f"≤ {target:g} µs: {'ok' if sec * 1e6 <= target else 'MISSED'}"
        )
        print(f"{n:>5}  {name:<26}{sec * 1e6:>12.1f}  {ratio}  {tgt}")
    if KalmanFilter is None:
        print("(filterpy not installed: its rows were skipped)")
    # Cross-check: scipy's DARE against the doubling iteration at the smallest N.
    if min(sizes) > 128:
        return
    model, _ = scenario(min(sizes))
    disc = discretise(model, DT_S)
    c = np.asarray(model.c_axis)
    t0 = time.perf_counter()
    p1 = steady_state_prior(disc.f_axis, c, SIGMA**2, SIGMA**2, "scipy")
    t1 = time.perf_counter()
    p2 = steady_state_prior(disc.f_axis, c, SIGMA**2, SIGMA**2, "doubling")
    t2 = time.perf_counter()
    diff = np.abs(p1 - p2).max() / np.abs(p1).max()
    print(
        f"\nRiccati at N = {min(sizes)}: scipy {1e3 * (t1 - t0):.1f} ms, doubling "
        f"{1e3 * (t2 - t1):.1f} ms, relative difference {diff:.1e}"
    )


if __name__ == "__main__":
    sys.exit(main())
