"""Who is in the swarm: losing a vehicle, taking it back, and what the formation does then.

The fusion center hears each vehicle every step (a measurement, or in the SITL its tick's
acknowledgement). A vehicle silent for `loss_timeout_steps` steps in a row is declared lost at
that step; one heard again after that rejoins. Either way the in-neighbours are re-selected
among the living by the scenario's own rule (`MeasurementGraph.among`), the filter's
measurement model is re-formed for the new rows with the estimate and covariance carried over
(`BaseFilter.remodel`), and every vehicle whose in- or out-neighbours changed is told
(docs/wire.md, MQS_NEIGHBOURS). A vehicle taken back has its covariance forgotten
(`BaseFilter.forget_agent`), so its first measurements decide its estimate, and it is
answered once one is in, never from its stale estimate.

A lost leader leaves the formation without one of its three defining points, so the scenario
chooses (`lost_leader`): its planned path stands in for it in every follower's α-weighted sum
(the formation stays the planned homogeneous map), and with "hold" (the default) the whole
formation also comes to rest along its path (`warp_to_stop`); with "continue" it flies on to
the goal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FAULT_KINDS = ("vehicle_loss", "link_cut")
LOST_LEADER_POLICIES = ("hold", "continue")
DEFAULT_LOSS_TIMEOUT_STEPS = 25  # 0.25 s at the paper's Δt: ten times a 20 ms radio's delay
DEFAULT_HOLD_STOP_S = 5.0  # how long the formation takes to come to rest on a lost leader


@dataclass(frozen=True)
class PlannedFault:
    """One `[[faults]]` entry: at t_s, agent `agent_id`'s process dies (vehicle_loss) or its
    radio goes quiet both ways for `duration_s` (link_cut: it flies on what it was last told)."""

    kind: str
    agent_id: int
    t_s: float
    duration_s: float | None = None

    def steps(self, dt_s: float) -> tuple[int, int | None]:
        """(first step affected, first step after a cut or None): whole steps of dt_s."""
        k0 = int(round(self.t_s / dt_s))
        if self.duration_s is None:
            return k0, None
        return k0, k0 + max(int(round(self.duration_s / dt_s)), 1)

    def describe(self) -> str:
        what = "process dies" if self.kind == "vehicle_loss" else "radio cut"
        tail = "" if self.duration_s is None else f" for {self.duration_s:g} s"
        return f"agent {self.agent_id}: {what} at t = {self.t_s:g} s{tail}"


@dataclass(frozen=True)
class MembershipSpec:
    """`[membership]`: when a silent vehicle is lost, and what the swarm does about it."""

    loss_timeout_steps: int = DEFAULT_LOSS_TIMEOUT_STEPS
    reselect: bool = True  # false: keep the start's in-neighbours (the graph only shrinks)
    lost_leader: str = "hold"
    hold_stop_s: float = DEFAULT_HOLD_STOP_S


@dataclass(frozen=True)
class SwarmChange:
    """A vehicle lost or rejoined at `step`, and what that re-selected (agent ids, 1-based):
    `reselected` follower id -> (its in-neighbours before, after); `unanchored` the living
    agents left without a chain to a living leader; `policy` the lost-leader policy applied."""

    kind: str  # "lost" | "rejoined"
    agent_id: int
    step: int
    t_s: float
    reselected: dict[int, tuple[tuple[int, ...], tuple[int, ...]]]
    unanchored: tuple[int, ...] = ()
    policy: str | None = None

    def describe(self) -> str:
        what = [f"agent {self.agent_id} {self.kind} at t = {self.t_s:.2f} s (step {self.step})"]
        if self.policy is not None:
            what.append(f"leader policy {self.policy!r}")
        for f, (old, new) in self.reselected.items():
            show = ", ".join(map(str, new)) if new else "nobody"
            what.append(f"follower {f} now measures {show} (was {', '.join(map(str, old))})")
        if self.unanchored:
            what.append(f"not anchored to a living leader: {', '.join(map(str, self.unanchored))}")
        return "; ".join(what)

    def to_dict(self) -> dict:
        return {
            "kind": self.kind,
            "agent_id": self.agent_id,
            "step": self.step,
            "t_s": self.t_s,
            "reselected": {str(f): [list(o), list(n)] for f, (o, n) in self.reselected.items()},
            "unanchored": list(self.unanchored),
            "policy": self.policy,
            "detail": self.describe(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> SwarmChange:
        return cls(
            d["kind"], d["agent_id"], d["step"], d["t_s"],
            {int(f): (tuple(o), tuple(n)) for f, (o, n) in d["reselected"].items()},
            tuple(d["unanchored"]), d["policy"],
        )  # fmt: skip


def _smoothstep7(tau: np.ndarray) -> tuple[np.ndarray, ...]:
    """p(τ) = 35τ⁴ − 84τ⁵ + 70τ⁶ − 20τ⁷ and its first three derivatives: 0 → 1 on [0, 1]
    with its first three derivatives zero at both ends; ∫₀¹ p = 1/2."""
    t = tau
    p = t**4 * (35 - 84 * t + 70 * t**2 - 20 * t**3)
    p1 = 140 * t**3 * (1 - t) ** 3
    p2 = 420 * t**2 * (1 - t) ** 2 * (1 - 2 * t)
    p3 = 840 * t * (1 - t) * (1 - 5 * t + 5 * t**2)
    return p, p1, p2, p3


def warp_to_stop(t_s: np.ndarray, t0_s: float, stop_s: float) -> np.ndarray:
    """The plan's time σ(t) that slows from σ̇ = 1 at t0 to rest over stop_s, and its
    derivatives: (K, 5) of σ, σ̇, σ̈, σ⃛, σ⁗. σ̇ = 1 − p((t − t0)/stop_s) with p a degree-7
    smoothstep, so σ's derivatives up to the fourth are continuous at both ends and the
    formation stops stop_s / 2 of plan time after t0."""
    t = np.asarray(t_s, dtype=float)
    tau = np.clip((t - t0_s) / stop_s, 0.0, 1.0)
    p, p1, p2, p3 = _smoothstep7(tau)
    big_p = tau**5 * (7 - 14 * tau + 10 * tau**2 - 2.5 * tau**3)  # ∫₀^τ p
    out = np.empty((t.size, 5))
    out[:, 0] = np.where(t < t0_s, t, t0_s + stop_s * (tau - big_p))
    out[:, 1] = 1.0 - p
    out[:, 2] = -p1 / stop_s
    out[:, 3] = -p2 / stop_s**2
    out[:, 4] = -p3 / stop_s**3
    return out


def held_plan(trajectory, k0: int, n_steps: int, dt_s: float, stop_s: float):
    """A "hold" from step k0 on: (the leaders' reference (n_steps − k0 − 1, 3, 5, 3) and the
    plan's time (n_steps − k0 − 1,) of steps k0 + 1 … n_steps − 1), the plan slowed to rest
    from t = k0·Δt over stop_s (`warp_to_stop`). The fusion center flies it; a log's view
    rebuilds it from the run's changes (`first_hold`)."""
    t = np.arange(k0 + 1, n_steps) * dt_s
    sigma = warp_to_stop(t, k0 * dt_s, stop_s)
    return compose_reference(trajectory.leader_reference_many(sigma[:, 0]), sigma), sigma[:, 0]


def first_hold(changes: list[dict]) -> int | None:
    """The step a run's first lost leader put the formation on "hold" (`SwarmChange` dicts),
    or None."""
    return next(
        (
            c["step"]
            for c in changes
            if c["kind"] == "lost" and c["agent_id"] <= 3 and c.get("policy") == "hold"
        ),
        None,
    )


def compose_reference(ref_sigma: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """r(σ(t)) and its time derivatives 0..4 (Faà di Bruno) from the plan's derivatives in σ,
    ref_sigma (K, 3, 5, L) = [time, axis, order, leader], and σ's, sigma (K, 5)."""
    r = ref_sigma
    s1, s2, s3, s4 = (sigma[:, j][:, None, None] for j in range(1, 5))
    out = np.empty_like(r)
    out[:, :, 0] = r[:, :, 0]
    out[:, :, 1] = r[:, :, 1] * s1
    out[:, :, 2] = r[:, :, 2] * s1**2 + r[:, :, 1] * s2
    out[:, :, 3] = r[:, :, 3] * s1**3 + 3 * r[:, :, 2] * s1 * s2 + r[:, :, 1] * s3
    out[:, :, 4] = (
        r[:, :, 4] * s1**4
        + 6 * r[:, :, 3] * s1**2 * s2
        + r[:, :, 2] * (3 * s2**2 + 4 * s1 * s3)
        + r[:, :, 1] * s4
    )
    return out
