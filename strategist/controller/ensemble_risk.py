"""A plan's risk from the members of an ensemble forecast, and its risk in a strategist's words.

With an ensemble forecast the plan (made on the members' mean) is driven under every
member (:func:`strategist.simulator.ensemble.simulate_members`): the members that go
below the SoC floor, the first day and km where each does, how much energy it lacks
there, and the SoC each arrives with. The share of members that fail is the
probability of breaching the floor, as the members are equally likely weeks.

Without members the risk stays the P10 sun's (:func:`strategist.controller.risk.assess`),
said in the same terms: where the floor is first reached under the P10 sun, and the
energy short of it. Neither says an SoC below 0 or above 1: beyond the floor the risk is
a shortfall in kWh.

For robust planning on the members (``risk_method = "members"``: a floor that holds in
``risk_confidence`` of them) and sweeps over members, :class:`MemberRisk` keeps each
member's SoC at every node of the plan and the lowest in every segment
(:attr:`MemberRisk.runs`), and :class:`MemberSpread` the members about their mean, from
which the back-off (:func:`strategist.controller.risk.backoff`) takes the sun's part.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from strategist.controller.pipeline import drive_from
from strategist.controller.risk import Z10, PlanRisk
from strategist.model.vehicle import usable_energy_j
from strategist.plan import MemberRiskSummary, RiskSummary
from strategist.simulator.ensemble import MemberRuns, simulate_members
from strategist.simulator.forward import ForwardResult

__all__ = ["MemberRisk", "MemberSpread", "HoldingChange", "holding_change", "member_risk", "explain_risk",
           "AT_FLOOR_SOC"]

J_PER_KWH = 3.6e6
AT_FLOOR_SOC = 0.005
"""A plan whose own lowest SoC is this close to the floor runs down to it."""


@dataclass(frozen=True)
class MemberRisk:
    """A plan under each member of an ensemble forecast."""

    runs: MemberRuns
    """Each member's SoC along the plan (at its fine points, nodes and segments)."""
    floor_soc: float
    pack_j: float
    """The pack's usable energy, J (a SoC of 1)."""
    breach_state: np.ndarray
    """Per member: the first state of :attr:`runs` below the floor (-1: it holds)."""
    breach_km: np.ndarray
    """Per member: where it first goes below the floor, km (NaN: it holds)."""
    breach_day: np.ndarray
    """... on which driving day, 1-based (0: it holds)."""
    empty_km: np.ndarray
    """Per member: where its pack would be empty, km (NaN: never)."""

    @property
    def failing(self) -> np.ndarray:
        """The indices of the members that go below the floor."""
        return np.flatnonzero(self.breach_state >= 0)

    @property
    def probability_below_floor(self) -> float:
        return float(len(self.failing) / self.runs.n_members)

    @property
    def shortfall_kwh(self) -> np.ndarray:
        """Per member: the energy below the floor at its lowest, kWh (0: it holds)."""
        return np.maximum(self.floor_soc - self.runs.min_soc, 0.0) * self.pack_j / J_PER_KWH


def member_risk(problem, fwd: ForwardResult, initial, ensemble) -> MemberRisk:
    """The plan that ``fwd`` drove (from ``initial``, a :class:`strategist.nlp.ocp.InitialState`)
    under each member of ``ensemble`` (a forecast with members)."""
    runs = simulate_members(problem.route, problem.grid, problem.calendar, ensemble, problem.vehicle, fwd,
                            start_soc=initial.soc, start_node=initial.node, start_distance_m=initial.distance_m,
                            from_rest=initial.from_rest)
    floor = problem.vehicle.battery.soc_min
    state = runs.first_below(floor)
    clock = runs.at_state(state, runs.clock_s)
    day = np.where(state >= 0, problem.calendar.day_index(np.nan_to_num(clock), arrival=True) + 1, 0)
    return MemberRisk(runs=runs, floor_soc=floor, pack_j=usable_energy_j(problem.vehicle), breach_state=state,
                      breach_km=runs.at_state(state, runs.distance_m / 1000.0), breach_day=day,
                      empty_km=runs.at_state(runs.first_below(0.0), runs.distance_m / 1000.0))


@dataclass(frozen=True)
class MemberSpread:
    """The members' SoC about their mean along one plan: what an ensemble says the sun's
    error can take, for a floor that holds in a chosen share of the members.

    Indices are the plan's nodes from ``node0`` (its start), as a :class:`PlanRisk`'s."""

    node0: int
    node_dev_soc: np.ndarray
    """(members, nodes): each member's SoC at the node less the members' mean there."""
    low_dev_soc: np.ndarray
    """(members, nodes): ... its lowest in the segment to the node (a camp's evening, before
    the night's charge, included) less the members' mean of that lowest (0 at the start)."""

    @classmethod
    def of(cls, risk: MemberRisk, node0: int, sun_gain: float = 1.0) -> MemberSpread:
        """From the plan's run under each member; ``sun_gain``: the learned ratio of the
        measured sun to the forecast's, on the members' spread as on their mean."""
        node, low = risk.runs.node_soc, risk.runs.segment_min_soc
        node_dev = sun_gain * (node - node.mean(axis=0))
        low_dev = np.zeros_like(node_dev)
        low_dev[:, 1:] = sun_gain * (low - low.mean(axis=0))
        return cls(node0=node0, node_dev_soc=node_dev, low_dev_soc=low_dev)

    def shortfall(self, first, k, share: float) -> np.ndarray:
        """The SoC the sun takes between nodes ``first`` and ``k`` (arrays alike) in all but
        at most ``1 - share`` of the members, against their mean: at each k the members'
        lowest SoC to k less their SoC at ``first``, its order statistic that at least
        ``share`` of them are above (not an interpolated quantile: the floor must hold in
        that many members), negated; never negative (members brighter than the mean take
        nothing). Per node: where different members are the dark ones on different days,
        fewer than ``share`` may hold over the whole plan."""
        if not 0.0 < share <= 1.0:
            raise ValueError("share must be in (0, 1]")
        loss = self.low_dev_soc[:, np.asarray(k)] - self.node_dev_soc[:, np.asarray(first)]
        may_fail = int(np.floor((1.0 - share) * len(loss) + 1e-9))
        return np.maximum(-np.partition(loss, may_fail, axis=0)[may_fail], 0.0)


ADVICE_CHANGES_KMH = (1.0, 2.0, 3.0, 5.0, 8.0)
"""The speed changes (less, km/h, on one driving day) the risk tries for members that fail."""


@dataclass(frozen=True)
class HoldingChange:
    """A speed change on one driving day and the members the floor then holds in."""

    day: int
    """Driving day, 1-based (as the breach days)."""
    slower_kmh: float
    """How much slower on that day, km/h (every node of the day that is ahead)."""
    holding: int
    members: int
    later_min: float
    """How much later the plan finishes for it, minutes."""


def holding_change(problem, rollout, initial, ensemble, risk: MemberRisk, *, step_m: float = 250.0,
                   changes_kmh=ADVICE_CHANGES_KMH) -> HoldingChange | None:
    """The least slowing on one driving day, up to the first day a member fails, that
    holds the floor in every member (each candidate driven forward, ``step_m`` steps,
    and under every member); where none of ``changes_kmh`` does, the change that holds it
    in the most. None: no member fails."""
    if not len(risk.failing):
        return None
    cal, n = problem.calendar, risk.runs.n_members
    k0 = initial.node
    speeds = np.asarray(rollout.speed_ms, dtype=float)
    node_day = cal.day_index(np.asarray(rollout.clock_s, dtype=float)[k0:], arrival=True) + 1
    lowest = problem.settings.min_speed_kmh / 3.6

    def drive(v) -> tuple[int, float]:
        fwd = drive_from(problem, v, initial, problem.weather, step_m=step_m)
        return int((member_risk(problem, fwd, initial, ensemble).breach_state < 0).sum()), fwd.finish_clock_s

    base_finish = drive(speeds)[1]

    def slower(day: int, nodes: np.ndarray, dv: float) -> HoldingChange:
        v = speeds.copy()
        v[nodes] = np.maximum(v[nodes] - dv / 3.6, np.minimum(lowest, v[nodes]))
        held, finish = drive(v)
        return HoldingChange(day, dv, held, n, (finish - base_finish) / 60.0)

    best: HoldingChange | None = None
    for day in range(int(np.min(risk.breach_day[risk.failing])), int(node_day[0]) - 1, -1):
        nodes = k0 + np.flatnonzero(node_day == day)
        if not len(nodes):
            continue
        most = slower(day, nodes, changes_kmh[-1])  # slower holds more: the largest first
        if most.holding < n:
            if best is None or most.holding > best.holding:
                best = most
            continue
        for dv in changes_kmh[:-1]:
            found = slower(day, nodes, dv)
            if found.holding == n:
                most = found
                break
        if best is None or best.holding < n or most.slower_kmh < best.slower_kmh:
            best = most
    return best


def _days(days) -> str:
    days = sorted({int(d) for d in days})
    return f"day {days[0]}" if len(days) == 1 else f"days {days[0]}-{days[-1]}"


def _km_span(lo: float, hi: float) -> str:
    return f"at km {lo:.0f}" if round(lo) == round(hi) else f"between km {lo:.0f} and {hi:.0f}"


def _members_summary(risk: MemberRisk) -> MemberRiskSummary:
    runs, bad = risk.runs, risk.failing
    holding = np.flatnonzero(risk.breach_state < 0)
    arrival = np.clip(runs.final_soc, 0.0, 1.0)
    p10, p50, p90 = (float(np.percentile(arrival, q)) for q in (10.0, 50.0, 90.0))
    fan = np.clip(np.percentile(runs.node_soc, [0.0, 10.0, 50.0, 90.0, 100.0], axis=0), 0.0, 1.0).round(4)
    return MemberRiskSummary(
        members=runs.n_members, holding=len(holding), probability_below_floor=risk.probability_below_floor,
        failing=[runs.names[i] for i in bad], breach_days=sorted({int(d) for d in risk.breach_day[bad]}),
        breach_km_min=float(np.min(risk.breach_km[bad])) if len(bad) else None,
        breach_km_max=float(np.max(risk.breach_km[bad])) if len(bad) else None,
        worst_shortfall_kwh=float(np.max(risk.shortfall_kwh)), running_empty=int(np.isfinite(risk.empty_km).sum()),
        lowest_soc=float(np.clip(np.min(runs.min_soc[holding]), 0.0, 1.0)) if len(holding) else None,
        arrival_soc_p10=p10, arrival_soc_p50=p50, arrival_soc_p90=p90,
        fan_km=(runs.distance_m[runs.node_point] / 1000.0).round(3).tolist(), fan_soc_min=fan[0].tolist(),
        fan_soc_p10=fan[1].tolist(), fan_soc_p50=fan[2].tolist(), fan_soc_p90=fan[3].tolist(),
        fan_soc_max=fan[4].tolist())


def _members_statement(s: MemberRiskSummary, risk: MemberRisk) -> str:
    n, bad = s.members, risk.failing
    if not len(bad):
        said = f"the floor holds in all {n} members (the lowest SoC {s.lowest_soc:.3f})"
    else:
        who = f"the {len(bad)} that fail reach" if len(bad) > 1 else "the 1 that fails reaches"
        assert s.breach_km_min is not None and s.breach_km_max is not None  # (members that fail breach somewhere)
        said = (f"the floor holds in {s.holding} of {n} members; {who} it on {_days(s.breach_days)} "
                f"{_km_span(s.breach_km_min, s.breach_km_max)} (the worst {s.worst_shortfall_kwh:.1f} kWh short of it)")
        if s.running_empty:
            first = float(np.nanmin(risk.empty_km))
            said += f"; {s.running_empty} would empty the pack before the finish (the first at km {first:.0f})"
    if s.advice_day is not None and s.advice_slower_kmh is not None and s.advice_later_min is not None:
        said += (f"; {s.advice_slower_kmh:g} km/h less on day {s.advice_day} holds it in {s.advice_holding} of {n} "
                 f"(finishing {s.advice_later_min:.0f} min later)")
    return said + f"; arrival SoC {s.arrival_soc_p10:.2f} to {s.arrival_soc_p90:.2f} (P10 to P90 of the members)"


def _p10_terms(problem, rollout, initial, found: PlanRisk) -> tuple[str, int | None, float | None, float]:
    """The P10 risk in the members' terms: the statement, the first day and km below the
    floor under the P10 sun, and the energy short of it at the worst node, kWh."""
    k0, floor = initial.node, problem.vehicle.battery.soc_min
    soc = np.asarray(rollout.soc[k0:], dtype=float)
    low = soc - Z10 * found.sigma_soc
    km = problem.grid.node_m[k0:] / 1000.0
    below = np.flatnonzero(low < floor - 1e-9)
    chance = f"P(below the floor) {found.probability_below_floor:.0%}"
    at_floor = ""
    if float(np.min(soc)) - floor < AT_FLOOR_SOC:
        i = int(np.argmin(soc))
        at_floor = (f" (the plan itself runs down to the floor at km {km[i]:.0f}: any sun short of the forecast "
                    "takes it below)")
    if not len(below):
        return (f"under the P10 sun the floor holds (the lowest SoC {found.p10_min_soc:.3f} at km "
                f"{found.p10_margin_km:.0f}); {chance}{at_floor}", None, None, 0.0)
    i = int(below[0])
    day = int(problem.calendar.day_index(np.asarray(rollout.clock_s[k0 + i]), arrival=True)) + 1
    short = float((floor - np.min(low)) * usable_energy_j(problem.vehicle) / J_PER_KWH)
    return (f"under the P10 sun the floor is reached on day {day} at km {km[i]:.0f}, and the plan is "
            f"{short:.1f} kWh short of it at km {km[int(np.argmin(low))]:.0f}; {chance}{at_floor}", day,
            float(km[i]), short)


def explain_risk(summary: RiskSummary, problem, rollout, initial, fwd: ForwardResult, found: PlanRisk,
                 forecast, advise: bool = True) -> MemberRisk | None:
    """Fill ``summary``'s readable fields (statement, first breach, shortfall; with an
    ensemble ``forecast``, its members', and with ``advise`` where members fail the
    speed change that holds them, :func:`holding_change`) for the plan ``rollout`` from
    ``initial``, checked by ``fwd``, whose P10 risk is ``found``. Returns the members'
    risk (None: the forecast has no members)."""
    said, day, km, short = _p10_terms(problem, rollout, initial, found)
    summary.statement, summary.first_breach_day, summary.first_breach_km, summary.shortfall_kwh = said, day, km, short
    if not getattr(forecast, "n_members", 0):
        return None
    risk = member_risk(problem, fwd, initial, forecast)
    members = _members_summary(risk)
    bad = risk.failing
    change = holding_change(problem, rollout, initial, forecast, risk) if advise else None
    if change is not None:
        members.advice_day, members.advice_slower_kmh = change.day, change.slower_kmh
        members.advice_holding, members.advice_later_min = change.holding, change.later_min
    summary.members = members
    summary.statement = _members_statement(members, risk)
    summary.first_breach_day = int(np.min(risk.breach_day[bad])) if len(bad) else None
    summary.first_breach_km = members.breach_km_min
    summary.shortfall_kwh = members.worst_shortfall_kwh
    return risk
