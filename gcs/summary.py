"""The text a person reads after planning or flying: the plan, the run's table, its verdict,
the clock, lost vehicles and link faults. Both engines' results print through here.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING

from mavwire.link import REJECTIONS

if TYPE_CHECKING:
    from gcs.engine import RunResult
    from gcs.mission import MissionPlan
    from gcs.scenario import Scenario

PAPER_TSTAR_S = 640.0  # the paper's T* for its own (unpublished) scenario


def _is_default(sc: Scenario) -> bool:
    """Whether ``sc`` is the embedded default scenario (the one the README sets beside the
    paper's)."""
    return sc.source == "<embedded default.toml>"  # `gcs.scenario.load_scenario(None)`


def format_plan(sc: Scenario, plan: MissionPlan) -> str:
    lines = [f"scenario: {sc.source}", "waypoints Γ (m):"]
    for i, w in enumerate(plan.path.waypoints_m, start=1):
        lines.append(f"  Γ{i:<3d} x = {w[0]:8.2f}  y = {w[1]:8.2f}  z = {w[2]:7.2f}")
    lines.append(f"path length: {plan.path.length_m:.2f} m")
    if sc.latency.active:
        lines.append(f"latency: {sc.latency.describe()} (every candidate flies it)")
    lines.append(
        f"footprint radius {plan.path.footprint_radius_m:.3f} m, "
        f"obstacles inflated by {plan.path.inflation_radius_m:.3f} m"
    )
    if plan.tstar is not None:
        ts = plan.tstar
        robust = getattr(ts, "runs", 0)  # `gcs.robust_tstar.RobustTStarResult`
        noise = (
            f"{robust} seeds a candidate, safe when the success rate is shown >= {ts.success:g} "
            f"at confidence {ts.confidence:g}"
            if robust
            else ("noise-free" if ts.noise_free else "seeded noise")
        )
        lines.append(
            f"T* search: [{ts.t_min_s:g}, {ts.t_max_s:g}] s, tolerance {ts.tolerance_s:g} s, "
            f"{len(ts.candidates)} candidates, {noise}"
        )
        if robust:
            lines.append("  T (s)       safe/runs   success rate (one-sided bounds)  failed")
            for c in sorted(ts.candidates, key=lambda c: c.total_time_s):
                failed = ", ".join(f"{k} {n}" for k, n in sorted(c.failed_by.items())) or "-"
                verdict = "feasible  " if c.feasible else "infeasible"
                lines.append(
                    f"  {c.total_time_s:9.3f}  {c.successes:4d}/{c.runs:<4d}  "
                    f"[{c.lower:.3f}, {c.upper:.3f}]  {verdict}  {failed}"
                )
        lines.append(f"  {ts.reason}")
    if plan.total_time_s is None:
        lines.append("T*: none feasible in the search range")
    else:
        which = "T*" if plan.tstar is not None else "T (given)"
        if getattr(plan.tstar, "runs", 0):
            which = "robust T*"
        # the paper's T* belongs to its own scenario: a reference beside the default one only
        paper = f"   (paper, its own scenario: {PAPER_TSTAR_S:g} s)" if _is_default(sc) else ""
        lines.append(f"{which} = {plan.total_time_s:.3f} s{paper}")
    return "\n".join(lines)


def format_link_age(summary: dict) -> str | None:
    """Real time: how old measurements reached the fusion center, the latency to plan with."""
    age = (summary.get("clock") or {}).get("uplink_age_ms")
    if not age:
        return None
    return (
        f"real time: measurements reached the fusion center {age['mean']:.2f} ms after they "
        f"were taken by its clock (mean; max {age['max']:.2f} ms; vehicles run up to half a "
        f"step ahead of it): mqs plan --latency-ms {max(age['mean'], 0.0):.2f} gives T* for "
        "this latency, in whole steps (any delay rounds up to one)"
    )


def format_clock(summary: dict) -> str | None:
    """A line for a real-time SITL run that did not keep its clock (`summary["clock"]`), else
    None: its safety figures then reflect an overloaded machine as much as the method."""
    clock = summary.get("clock") or {}
    over = summary.get("overrun") or {}
    events = over.get("events") or []
    if events:
        first, last = events[0], events[-1]
        head = (
            f"real time: the fusion center fell {first['behind_steps']} steps behind its clock "
            f"(more than {over['threshold_steps']}) at t = {first['t_s']:.2f} s"
        )
        if over.get("stopped_at_step") is not None:
            return (
                f"{head}: stopped there (--on-overrun stop), so that no vehicle flew on stale "
                "data; lower --speedup, or --on-overrun slow"
            )
        slows = sum(e["action"] == "slow" for e in events)
        faster = len(events) - slows
        again = f", {faster} time(s) faster again" if faster else ""
        return (
            f"{head}: slowed from ×{clock.get('speedup', 0):g}, ending at "
            f"×{over.get('final_speedup') or last['speedup']:.3g} ({slows} slow-down(s){again}, "
            f"the last change at t = {last['t_s']:.2f} s; --on-overrun slow), vehicles "
            "following; lower --speedup to fly at one speed"
        )
    if clock.get("kept") is not False:
        return None
    return (
        f"real time: asked ×{clock['speedup']:g}, made ×{clock['achieved_speedup']:.2f}: the "
        "fusion center could not keep the clock, so the vehicles flew on late setpoints "
        f"({summary.get('sends_skipped', 0)} steps' setpoints not sent); lower --speedup, or "
        "fly --clock lockstep"
    )


def format_run(sc: Scenario, run: RunResult) -> str:
    return format_run_dict(sc, run.to_dict())


def format_run_dict(sc: Scenario, run: dict) -> str:
    """The run summary table, from `RunResult.to_dict()` (both engines produce it)."""
    s = run["safety"]
    delta = sc.safety.delta_m
    wmax = sc.safety.omega_max_rad_s
    eps = sc.safety.vehicle_radius_m
    sim_s = run["steps_run"] * run["dt_s"]
    lines = [
        f"flew T = {run['total_time_s']:.3f} s: {run['steps_run']}/{run['n_steps']} steps of "
        f"{run['dt_s']:g} s in {run['wall_time_s']:.2f} s wall "
        f"({sim_s / max(run['wall_time_s'], 1e-9):.1f}× real time)",
        "",
        " agent  role      max ‖r−r_d‖ (m)  max ω_r (rad/s)  max ‖r̂−r‖ (m)  rms ‖r̂−r‖ (m)",
    ]
    for i in range(len(s["max_tracking_error_m"])):
        role = "leader" if i < 3 else "follower"
        lines.append(
            f" {i + 1:5d}  {role:8s}  {s['max_tracking_error_m'][i]:15.6f}  "
            f"{s['max_rotor_speed_rad_s'][i]:15.1f}  {run['max_estimation_error_m'][i]:13.4f}  "
            f"{run['rms_estimation_error_m'][i]:13.4f}"
        )
    v = run["first_violation"]
    if run["feasible"]:
        verdict = "safe: yes"
    elif v is not None:
        who = f"agent {v['agent_id']}" if v["agent_id"] else "swarm"
        # a divergence has no value against a limit, only its detail
        value = "" if v["condition"] == "diverged" else (
            f"(value {v['value']:.6g}, limit {v['limit']:.6g}) "
        )  # fmt: skip
        verdict = (
            f"safe: NO — first violation: {v['condition']} by {who} at t = {v['t_s']:.2f} s "
            f"{value}{v['detail']}"
        )
    else:
        verdict = "safe: run incomplete"
    lines += [
        f" limits            δ = {delta:<12g}  ω_max = {wmax:<9g}",
        "",
        f"min inter-agent distance {s['min_separation_m']:.3f} m (limit 2ε = {2 * eps:.3f} m)",
        f"min obstacle clearance   {s['min_obstacle_clearance_m']:.3f} m (limit ε = {eps:.3f} m)",
        f"min σ_min(Q)·d_min       {s['min_certificate_m']:.3f} m "
        f"(limit 2(δ+ε) = {2 * (delta + eps):.3f} m)",
    ]
    tail = s.get("tail") or {}
    tail_s = (run["steps_run"] - 1) * run["dt_s"] - run["total_time_s"]
    if tail.get("from_s") is not None and tail_s > 0:  # the settling tail after T, apart
        lines.append(
            f"after T ({tail_s:.2f} s holding the goal): max ‖r−r_d‖ "
            f"{max(tail['max_tracking_error_m']):.6f} m, max ω_r "
            f"{max(tail['max_rotor_speed_rad_s']):.1f} rad/s"
        )
    if run.get("latency"):
        lines.append(format_latency(run["latency"], run["dt_s"]))
    lines.append(verdict)
    return "\n".join(lines)


def format_latency(lat: dict, dt_s: float) -> str:
    """What the `[latency]` links did (`gcs.latency.DelayLine.report`), in two lines."""
    ms = 1e3 * dt_s
    head = (
        f"latency {lat['one_way_ms']:g} ± {lat['jitter_ms']:g} ms one way, in whole steps of "
        f"{ms:g} ms: uplink {lat['uplink_steps_mean']:.2f} mean ({lat['uplink_steps_max']} "
        f"max), downlink {lat['downlink_steps_mean']:.2f} mean ({lat['downlink_steps_max']} max)"
    )
    if not lat["compensate"]:
        return (
            head
            + "\n  not compensated: measurements filtered when they came, answers flown as sent"
        )
    return head + (
        f"\n  compensated: {lat['late_applied']} late measurements filtered at their own step "
        f"({lat['steps_refiltered']} steps filtered again), {lat['late_dropped']} older than "
        f"the {lat['history_steps'] * ms:g} ms history dropped; vehicles carried answers "
        f"forward ({lat['stale_answers']} overtaken on the way)"
    )


def format_changes(changes: list[dict], lost: list[int] = ()) -> str:
    """`vehicles lost: none`, or one line per vehicle lost or taken back, with what the fusion
    center re-selected (`SwarmChange.describe`); `lost` (SITL) adds vehicles whose link went
    silent too late in the run to be declared lost."""
    declared = {c["agent_id"] for c in changes if c["kind"] == "lost"}
    late = [i for i in lost if i not in declared]
    if not changes and not late:
        return "vehicles lost: none"
    lines = ["swarm changes:"] + ["  " + c["detail"] for c in changes]
    lines += [f"  agent {i} fell silent (too late in the run to be declared lost)" for i in late]
    return "\n".join(lines)


def format_faults(summary: dict) -> str:
    """Link faults that were on, and what each vehicle's uplink delivered to the filter."""
    f = summary["link_faults"]

    def unseeded(spec: str | None) -> str:
        return "clean" if spec is None else spec.rsplit(",seed=", 1)[0]

    lines = [f"link faults (each link its own seed): downlink {unseeded(f['downlink'])}"]
    ups = {unseeded(s) for s in f["uplinks"].values()}
    if len(ups) == 1:
        lines.append(f"  uplinks {ups.pop()}")
    else:
        lines += [f"  uplink {i}: {unseeded(s)}" for i, s in f["uplinks"].items()]
    lines.append(" agent  steps without its measurement  late  duplicate  retransmits")
    for i, ls in summary["links"].items():
        m = ls["measurements"]
        lines.append(
            f" {i:>5}  {m['steps_incomplete']:>29}  {m['late']:>4}  {m['duplicate']:>9}  "
            f"{ls['retransmits']:>11}"
        )
    return "\n".join(lines)


def rejections(peers: dict[str, dict]) -> dict:
    """What the fusion center's link refused, from the summary's per-address counters
    (``peers``: address -> `PeerStats` fields): `tally_rejections` of their rejection
    counters."""
    return tally_rejections(
        (addr, {r: st.get(r, 0) for r in REJECTIONS}) for addr, st in peers.items()
    )


def tally_rejections(items: Iterable[tuple[str, Mapping[str, int]]]) -> dict:
    """(address, {reason: frames}) pairs summed: ``by_reason`` (reason -> frames) and
    ``by_address`` (address -> reason -> frames), only what is not zero, sorted."""
    by_reason: dict[str, int] = {}
    by_address: dict[str, dict[str, int]] = {}
    for addr, reasons in items:
        for r, n in reasons.items():
            if n:
                mine = by_address.setdefault(addr, {})
                mine[r] = mine.get(r, 0) + int(n)
                by_reason[r] = by_reason.get(r, 0) + int(n)
    return {
        "by_reason": dict(sorted(by_reason.items())),
        "by_address": {a: dict(sorted(c.items())) for a, c in sorted(by_address.items())},
    }


def format_rejections(rejected: dict) -> str | None:
    """One line on what the link refused (None: nothing): totals by reason, and from how many
    addresses."""
    if not rejected["by_reason"]:
        return None
    reasons = ", ".join(f"{r} {n}" for r, n in rejected["by_reason"].items())
    n_addr = len(rejected["by_address"])
    return (
        f"the fusion center's link refused frames: {reasons} (from {n_addr} "
        f"address{'es' if n_addr != 1 else ''}; by address in --json and mqs inspect)"
    )
