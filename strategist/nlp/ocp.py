"""The minimum-time NLP: space-domain direct multiple shooting (MODEL.md sections 2-7).

Built once for a planning grid; solved many times for different initial states, warm
starts and forecasts (the environment tables are data the NLP reads through callbacks,
:mod:`strategist.nlp.table_lookup`). Equation numbers refer to the seed paper.

Decision variables, stage-ordered so the KKT matrix is banded:
``[x_0, u_0, x_1, u_1, ..., x_N]`` with node states ``x_k = (t_k, E_k, SoC_k, eps_lo_k,
eps_hi_k)`` (race clock in hours, kinetic energy per unit mass in hJ/kg, state of charge,
SoC slacks of eq. 12-13) and segment controls ``u_k = (a+_k, a-_k, F_drag_k)`` (eq. 10b;
drag in hN). Per segment ``k`` (length ``h_k``, from node ``k`` to ``k+1``):

- speed: ``v = sqrt(2 E)``, segment mean ``vbar = (v_k + v_{k+1}) / 2``; the segment
  takes ``dt = h / vbar``, exact when the acceleration is constant over the segment;
- clock (eq. 15a): ``t_{k+1} = t_k + D_k + dt`` with ``D_k`` the control-stop time at node
  ``k`` (eq. 33-34d);
- kinetic energy (eq. 15b): ``(E_{k+1} - E_k) / h = a+ + a- - F_drag / m - g sin - C_r g cos``;
- drag (eq. 8): ``F_drag = 0.5 rho c_D A_f <(v - alpha_w w)^2>``, the mean over the
  segment with ``E`` linear in ``s`` (equal to ``(vbar - alpha_w w)^2`` at constant speed).
  Eq. 8a holds with equality (8b, ``F_drag >= -...``, stays as the seed writes it): the
  seed's relaxation ``F_drag >= ...`` is exact only where charge is worth something, and
  charge a full pack will spill, or that is left at a finish the car cannot reach
  sooner, is not: there IPOPT let the plan burn it on a drag the car does not have (the
  plan's SoC 0.027 below the car's before an October spill, 0.08 at a cloudy finish). The
  equality also cut IPOPT's iterations (the default's from 162 to under a hundred);
- charge (eq. 6, 15c): the solar energy ``Q(t_{k+1}) - Q(t_k + D_k)`` from the segment's
  cumulative table (:mod:`strategist.model.tables`), the battery root on the segment's mean
  power, and the overnight energy released by the smooth ramp (eq. 29-30) over the same
  clock interval;
- control stops: ``SoC`` jumps by the stored energy of the sun-facing array over the stop
  (eq. 32-33), from the stop's own table row;
- curtailment: what a full pack cannot take is spilled, as the MPPTs do: on leaving
  node ``k`` (after its stop charge; the array's surplus on the segment before it and the
  overnight charge included) the SoC over ``soc_max`` goes, through a softplus of width
  ``spill_smoothing_soc`` (smooth for IPOPT, exponentially nothing below the bound). The
  SoC maximum then always has an answer. (A spill *variable* with a small penalty was
  tried: IPOPT's barrier pushes a thousand of them into their interior at the first
  iterations' large mu, bleeding the pack: 1000 iterations without convergence.)
- SoC bounds (eq. 13) on the charge the car has: the dynamics' SoC plus the overnight
  energy already at the camp but still in the ramp (near-steps of ``night_step_s`` just
  after the camp for the minimum on arrival and just before it for the maximum); at a
  camp inside a segment the minimum, like the spill there, sees the night on a step a
  minute wide centred on the camp's clock.

A car's measured tables (docs/PLANNING.md, "Vehicle tables") enter through the physics functions of
:mod:`strategist.model.vehicle`, as smooth SX expressions (least-squares polynomials on
physical bases, :mod:`strategist.model.vehicle_tables`): C_r at the segment's
distance-mean speed in eq. 15b, the drag area at the yaw of the segment's apparent wind
in eq. 8 (the ``crosswind`` table column), the drive-loss map and regen by speed with its
cap (smoothed over :data:`~strategist.model.vehicle.REGEN_CAP_SMOOTHING_W`) in the motor
power, and R and V_oc at the SoC on leaving the node in eq. 6. The array table is not
here: it is in the sun's tables, evaluated numerically.

Objective (eq. 14, 34a): ``t_N + mu_eps * sum(eps) - mu_q SoC_N`` (a small reward for the SoC
left at the finish: see :meth:`RaceOCP._build`).

The NLP is an MX graph over one SX function per segment, mapped over all segments. IPOPT
gets its derivatives from that segment function's own Jacobian and Hessian (generated once,
compiled to machine code where a C compiler is found: :mod:`strategist.nlp.compiled`), with
the tables entering through their value, slope and curvature at the point: no AD through
the mapped graph or the tables, so building takes a fraction of a second (on the first
solve) and an iteration's derivatives a few milliseconds.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field, replace
from typing import Any

import casadi as ca
import numpy as np

from strategist.config import CorrectionConfig, PlannerSettings, VehicleConfig
from strategist.model.route import PlanningGrid
from strategist.model.smooth import softplus
from strategist.model.sun_scale import NEUTRAL, NIGHT_FAMILY, SunScale, either, night_window, sun_weight
from strategist.model.tables import EnvironmentTables
from strategist.model.vehicle import aero_drag_coefficient, grade_and_rolling_accel, max_drag_area_m2, usable_energy_j
from strategist.nlp.compiled import compiled
from strategist.nlp.segment import (
    CORRECTION_FIELDS,
    E_SCALE,
    F_SCALE,
    N_SEG_G,
    NU,
    NX,
    ROW,
    T_SCALE,
    SegmentContext,
    battery,
    correction_of,
    correction_values,
    segment_bounds,
    segment_equations,
)
from strategist.nlp.table_lookup import TableLookup

__all__ = ["RaceOCP", "InitialState", "OCPSolution", "Rollout"]

COARSE_STEP_M = 3000.0  # grids finer than about half this start cold solves from one this coarse
SLACK_FALLBACK_MAX_ITER = 400  # the least-violating plan after a proven-infeasible hard solve


@dataclass(frozen=True)
class InitialState:
    """Where a plan starts: the car's race clock and SoC at a place on the grid.

    ``node`` is the grid node at or behind the car; ``distance_m`` (None: at the node)
    puts the car part way along segment ``node``, which then starts there. ``speed_ms``
    None leaves the first speed free (a rolling start at the planned speed, as the
    paper's segment-average speeds); ``from_rest`` charges the kinetic energy of that
    speed to the battery (a standing start: the race start, or leaving a stop or camp).
    ``stop_done`` says the control stop at ``node`` (if any) is already accounted for:
    the clock and SoC given are those at its departure.
    """

    clock_s: float = 0.0
    soc: float = 0.95
    speed_ms: float | None = None
    node: int = 0
    from_rest: bool = True
    distance_m: float | None = None
    stop_done: bool = False


@dataclass(frozen=True)
class Setup:
    """The numbers a solve feeds the NLP besides the initial state (its parameters)."""

    k0: int
    h: np.ndarray
    slope: np.ndarray
    dur: np.ndarray
    """Control-stop time at nodes 0..N-1, s (0 where served or absent)."""
    start_mask: np.ndarray
    """1 at the node where a standing start draws the kinetic energy."""
    stop_active: np.ndarray
    """Per control stop: 1 if its charge and time are still ahead."""
    camp_step: float
    cap: np.ndarray
    """SoC above which the pack spills on leaving each node (soc_max; at the start a
    measured SoC above it, which the pack has and keeps)."""
    night_ratio: np.ndarray
    """Per segment: the nowcast's night energy over the forecast's (1: no nowcast)."""
    soc_reward: float = 0.0
    """Hours of objective per unit of SoC left at the finish (see RaceOCP.polish)."""
    camp_min: float = 0.0
    """1: with the night smoothed (camp_step 0), hold the minimum at a camp inside a
    segment too (the middle stage of :meth:`RaceOCP.solve_race`)."""
    sun: tuple[float, float, float, float, float] = NEUTRAL
    """The nowcast's (excess, since, rate, close) and the learned gain
    (:func:`strategist.model.sun_scale.sun_weight`)."""
    correction: tuple[float, ...] = (1.0, 1.0, 0.0, 0.0, 1.0, 1.0)
    """The car's corrections (:data:`CORRECTION_FIELDS`)."""


@dataclass(frozen=True)
class Rollout:
    """States and derived quantities of a solution (or of a guess), per node/segment."""

    clock_s: np.ndarray
    speed_ms: np.ndarray
    soc: np.ndarray
    """State of charge the car has on arriving at each node (the overnight charge at the
    camp included, in one step, as the car sees it)."""
    soc_departure: np.ndarray
    """... and on leaving each node (after a control stop's charge), shape (N,)."""
    soc_state: np.ndarray
    """The NLP's SoC state (the overnight charge spread over the ramp)."""
    accel_plus: np.ndarray
    accel_minus: np.ndarray
    drag_n: np.ndarray
    solar_power_w: np.ndarray
    battery_power_w: np.ndarray
    motor_power_w: np.ndarray
    night_energy_j: np.ndarray
    """Overnight energy the ramp releases in each segment, J."""
    stop_energy_j: np.ndarray
    """Energy the sun stores at each control stop (the night ramp's share left out), J."""
    wind_along_ms: np.ndarray
    air_density: np.ndarray
    spill: np.ndarray
    """Charge spilled (curtailed) on leaving each node, SoC, shape (N,)."""


@dataclass
class OCPSolution:
    status: str
    """'optimal', 'slack' (SoC bounds violated: no feasible plan), 'infeasible',
    'iteration_limit' or 'error'."""
    return_status: str
    iterations: int
    solve_time_s: float
    objective: float
    rollout: Rollout
    slack_lo: np.ndarray
    slack_hi: np.ndarray
    x: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray
    stats: dict = field(default_factory=dict)
    violation_lo: np.ndarray | None = None
    """SoC below soc_min at each node (slacks left out); see RaceOCP.soc_violations."""
    violation_hi: np.ndarray | None = None
    soc_reward: float = 0.0
    """The reward for the SoC left at the finish it was solved with (a polish's: see
    :meth:`RaceOCP.polish`), hours of race clock per unit of SoC."""
    floor_backoff: np.ndarray | None = None
    """The raise of the SoC floor per node it was solved with (None: the floor itself)."""
    start: InitialState | None = None
    """Where it was solved from."""

    @property
    def max_slack(self) -> float:
        return float(max(self.slack_lo.max(initial=0.0), self.slack_hi.max(initial=0.0)))


class RaceOCP:
    """The race NLP for one grid (a new grid is a new NLP; new tables of the same shape,
    another forecast's, are not: :meth:`set_tables`).

    The grid always spans the whole race; a re-plan from the car's current state fixes
    the nodes behind it and frees their constraints (IPOPT removes fixed variables), so
    one NLP serves every re-plan of the shrinking horizon, warm-started from the last.

    Parameters
    ----------
    grid : PlanningGrid
    tables : EnvironmentTables
    vehicle : VehicleConfig
    settings : PlannerSettings
    end_clock_s : float
        Race clock at which the event's last driving window closes.
    stop_close_clock_s : array, optional
        Latest race clock of arrival at each control stop (inf: no closing time).
    sun_rows : array, optional
        The forecast tables' segment row of each segment, where a nowcast's night ratios
        (:attr:`sun`) are given (a coarsened grid's; default: its own).

    A nowcast's sun (:attr:`sun`, set before solving) enters as parameters: the same NLP
    serves the forecast and every nowcast on it.
    """

    def __init__(self, grid: PlanningGrid, tables: EnvironmentTables, vehicle: VehicleConfig,
                 settings: PlannerSettings, *, end_clock_s: float, stop_close_clock_s=None, sun_rows=None):
        t_build = time.perf_counter()
        self.grid, self.tables, self.vehicle, self.settings = grid, tables, vehicle, settings
        self.end_clock_s = float(end_clock_s)
        self.n = n = grid.n_segments
        self._rows = np.arange(n) if sun_rows is None else np.asarray(sun_rows, dtype=int)
        self.sun: SunScale | None = None
        """The nowcast and learned gain the next solves believe (None: the tables' forecast)."""
        self.correction: CorrectionConfig | None = None
        """The car's corrections the next solves believe (None: the vehicle's own)."""
        self.stop_close_clock_s = (np.full(len(grid.stop_nodes), np.inf) if stop_close_clock_s is None
                                   else np.asarray(stop_close_clock_s, dtype=float))
        self.n_x = (NX + NU) * n + NX
        stage = np.arange(n + 1) * (NX + NU)
        self._ix = {name: stage + i for i, name in enumerate(("t", "E", "soc", "eps_lo", "eps_hi"))}
        for i, name in enumerate(("ap", "am", "fd")):
            self._ix[name] = stage[:n] + NX + i
        # Control stops the NLP charges at (a stop at the finish node has no segment).
        self._stops = [(j, k) for j, k in enumerate(grid.stop_nodes) if k < n]
        lo, hi = segment_bounds(vehicle)
        self._lbg = np.concatenate([np.tile(lo, n), [-np.inf]])
        self._ubg = np.concatenate([np.tile(hi, n), [vehicle.battery.soc_max]])
        self.n_g = len(self._lbg)
        # The CasADi NLP (the tables' lookups, the mapped graph, IPOPT) is
        # built on the first solve: the NumPy side (rollouts, the pre-checks that may
        # refuse the race, evaluations) needs none of it.
        self._nlp: dict[str, Any] = {}
        self._coarse = self._coarse_ocp()
        self.build_time_s = time.perf_counter() - t_build
        """Seconds spent building (the NumPy side at construction, the CasADi NLP at the first solve)."""

    def set_tables(self, tables: EnvironmentTables) -> bool:
        """Read another forecast's tables from the next solve on, with no rebuild (the
        tables are data the NLP's lookups hold, :mod:`strategist.nlp.table_lookup`).
        True if done; False if these tables do not fit this NLP (other outputs, rows,
        clock span or nights: a new NLP is needed)."""
        old = self.tables
        fits = (tables.outputs == old.outputs and tables.n_rows == old.n_rows
                and tables.n_segment_rows == old.n_segment_rows
                and tables.clock_knots_s[0] == old.clock_knots_s[0]
                and tables.clock_knots_s[-1] == old.clock_knots_s[-1]
                and np.array_equal(tables.night_clock_s, old.night_clock_s) and tables.night_ramp_s == old.night_ramp_s)
        if not fits:
            return False
        if self._coarse is not None:
            coarse, _ = self._coarse
            if not coarse.set_tables(tables.with_segment_rows(coarse._rows)):
                return False
        self.tables = tables
        return True

    def build_nlp(self) -> None:
        """Build the CasADi NLP and its IPOPT instance now (the first solve does it
        otherwise), adding the time to :attr:`build_time_s`."""
        if not self._nlp:
            t_build = time.perf_counter()
            self._build()
            self.build_time_s += time.perf_counter() - t_build

    # ------------------------------------------------------------------ per-solve numbers
    def setup(self, initial: InitialState, camp_step: float = 1.0, soc_reward: float = 0.0,
              camp_min: float = 0.0) -> Setup:
        g, n, k0 = self.grid, self.n, initial.node
        if not 0 <= k0 < n:
            raise ValueError(f"start node {k0} outside the grid (0..{n - 1})")
        h = g.seg_length_m.copy()
        if initial.distance_m is not None:
            ahead = g.node_m[k0 + 1] - initial.distance_m
            if not 0.0 < ahead <= h[k0] + 1e-6:
                raise ValueError(f"distance {initial.distance_m:.0f} m is not inside segment {k0}")
            h[k0] = ahead
        dur = g.stop_duration_at_node_s[:-1].copy()
        dur[:k0] = 0.0
        if initial.stop_done:
            dur[k0] = 0.0
        start = np.zeros(n)
        # A control stop still to serve at the start charges its stop-and-go kinetic loss
        # (the restart included, _node_jumps): a standing start on top would count the
        # restart twice (a re-plan on arrival lost 17-24 s against the plan through it).
        start[k0] = 1.0 if initial.from_rest and dur[k0] <= 0.0 else 0.0
        active = np.array([1.0 if (k > k0 or (k == k0 and not initial.stop_done)) else 0.0 for _, k in self._stops])
        cap = np.full(n, self.vehicle.battery.soc_max)
        # The start is what it is (a pack at or above soc_max spills nothing there).
        cap[k0] = max(cap[k0], initial.soc) + 12.0 * self.settings.spill_smoothing_soc
        sun = self.sun
        ratio = np.ones(n) if sun is None else np.asarray(sun.night_ratio, dtype=float)[self._rows]
        return Setup(k0, h, g.seg_slope.copy(), dur, start, active, float(camp_step), cap, ratio, float(soc_reward),
                     float(camp_min), NEUTRAL if sun is None else sun.parameters,
                     correction_values(self.correction or self.vehicle.correction))

    def _parameter_slices(self) -> dict[str, slice]:
        """Where each of a Setup's numbers sits in the NLP's parameter vector, in order."""
        n, n_stop = self.n, len(self._stops)
        sizes = (("h", n), ("slope", n), ("dur", n), ("start_mask", n), ("stop_active", n_stop), ("camp_step", 1),
                 ("cap", n), ("soc_reward", 1), ("camp_min", 1), ("night_ratio", n), ("sun", len(NEUTRAL)),
                 ("correction", len(CORRECTION_FIELDS)))
        out, at = {}, 0
        for name, size in sizes:
            out[name] = slice(at, at + size)
            at += size
        return out

    def parameters(self, setup: Setup) -> np.ndarray:
        return np.concatenate([np.atleast_1d(np.asarray(getattr(setup, name), dtype=float))
                               for name in self._parameter_slices()])

    def _e_pack(self, setup: Setup) -> float:
        """The pack's usable energy the solve believes, J."""
        return float(usable_energy_j(self.vehicle, correction_of(setup.correction)))

    def night_energy_j(self) -> np.ndarray:
        """The tables' overnight energy per row and night (J) with the learned gain and
        the nowcast's night (:attr:`sun`) in it."""
        e = self.tables.night_energy_j.copy()
        sun, nights = self.sun, self.tables.night_clock_s
        if sun is not None:
            e *= sun.gain
        if sun is None or sun.close_clock_s not in nights:  # no nowcast, or on the last day
            return e
        ratio = np.asarray(sun.night_ratio, dtype=float)[self._rows]
        stops = np.minimum(np.asarray(self.grid.stop_nodes, dtype=int), self.n - 1)  # a stop row: its leaving row's
        e[:, int(np.flatnonzero(nights == sun.close_clock_s)[0])] *= np.concatenate([ratio, ratio[stops]])
        return e

    def _sun_scaled(self, y: list, clocks: list, ratio, sun, lib) -> tuple[list, object]:
        """The table outputs at a segment's four clocks (:meth:`_clocks`) under the
        nowcast ``sun`` (module :mod:`strategist.model.sun_scale`): the array's energy
        times the mean of the factor at the two clocks (the segment's on its row, the
        stop's on the stop's), the night columns times the row's night ``ratio`` near the
        nowcast's night. Returns the four outputs and the segment's night factor."""
        excess, since, rate, close, gain = sun
        before, after = self.settings.night_step_s, self.settings.night_ramp_s
        out, nights = [], []
        for a, b in ((0, 1), (2, 3)):
            g = 0.5 * (sun_weight(clocks[a], excess, since, rate, close, lib, gain)
                       + sun_weight(clocks[b], excess, since, rate, close, lib, gain))
            near = either(night_window(clocks[a], close, before, after, lib),
                          night_window(clocks[b], close, before, after, lib))
            nu = gain * (1.0 + (ratio - 1.0) * near)
            w: Any = [g if name == "solar" else nu if name in NIGHT_FAMILY else 1.0 for name in self.tables.outputs]
            # One weight per output: a column of symbols, or rows over all segments.
            w = ca.vertcat(*w) if lib is ca else np.stack([np.broadcast_to(x, np.shape(y[a])[1:]) for x in w])
            out += [y[a] * w, y[b] * w]
            nights.append(nu)
        return out, nights[0]

    # ------------------------------------------------------------------ pieces shared by NLP and NumPy
    def _clocks(self, t_node_s, t_next_s, dur, lib):
        """The clocks a segment reads the tables at, clamped to their span: departure and
        arrival on its own row; arrival and departure of a control stop at its start
        node on the stop's row."""
        lo, hi = self.tables.clock_knots_s[0], self.tables.clock_knots_s[-1]
        clamp = (lambda x: ca.fmin(ca.fmax(x, lo), hi)) if lib is ca else (lambda x: np.clip(x, lo, hi))  # noqa: E731
        return [clamp(c) for c in (t_node_s + dur, t_next_s, t_node_s, t_node_s + dur)]

    def _node_jumps(self, e_scaled, dur, start_mask, stop_on, z0, z1, lib, corr):
        """SoC added at nodes: the control-stop charge (eq. 32-33) less the stop-and-go
        kinetic loss where ``stop_on`` (1 at a stop still ahead, else 0), minus a standing
        start's kinetic energy. ``z0``, ``z1``: the stop's table row on arrival and on
        departure (anything where ``stop_on`` is 0); ``corr``: the car's corrections.
        Returns (jump, stored energy, J)."""
        veh, io = self.vehicle, {name: i for i, name in enumerate(self.tables.outputs)}
        e_pack, m = usable_energy_j(veh, corr), veh.body.mass_kg
        kin_loss = 1.0 / veh.motor.efficiency - veh.motor.regen_efficiency
        fmax = ca.fmax if lib is ca else np.maximum
        start = m * E_SCALE * e_scaled / veh.motor.efficiency / e_pack
        solar = (z1[io["solar"]] - z0[io["solar"]]) / fmax(dur, 1.0)
        stored = -battery(-solar, veh, correction=corr) * dur + z1[io["night"]] - z0[io["night"]]
        gain = stop_on * (stored - m * E_SCALE * e_scaled * kin_loss)
        return -start_mask * start + gain / e_pack, stored

    def _stop_select(self) -> np.ndarray:
        """(stops, n) matrix putting per-stop numbers at their nodes."""
        select = np.zeros((len(self._stops), self.n))
        select[np.arange(len(self._stops)), [k for _, k in self._stops]] = 1.0
        return select

    # ------------------------------------------------------------------ NLP
    def _segment_functions(self) -> tuple[ca.Function, ca.Function, ca.Function]:
        """One segment's constraints as SX functions of its variables ``z = (x_k, u_k,
        x_k1)``: the residuals (N_SEG_G, then the SoC maximum on arrival, which only the
        last segment's node uses); the residuals and their Jacobian in ``z``; the Hessian
        (upper triangle) of their sum weighted by ``lam``.

        Inputs besides ``z``: ``q`` = (h, slope, slope spread, stop time at node k,
        standing start at node k, stop charge at node k on/off, camp_step); the tables at
        the four clocks of :meth:`_clocks` as value, slope and curvature (outputs x 4)
        around the centres ``c``. Each table output enters as its second-order Taylor
        polynomial around ``c``: IPOPT evaluates everything with ``c`` at the clocks of
        the point itself, where value, slope and curvature are the spline's, so the
        residuals and all their derivatives are exact.
        """
        veh, tab = self.vehicle, self.tables
        m = len(tab.outputs)
        z = ca.SX.sym("z", 2 * NX + NU)
        q = ca.SX.sym("q", 10 + len(NEUTRAL) + len(CORRECTION_FIELDS))
        c = ca.SX.sym("c", 4)
        table = [ca.SX.sym(f"table_d{i}", m, 4) for i in range(3)]
        xk, uk, xk1 = z[:NX], z[NX:NX + NU], z[NX + NU:]
        h, slope, grade_std, dur, start, stop_on, camp, cap, camp_min, ratio, *rest = ca.vertsplit(q)
        sun, corr = rest[:len(NEUTRAL)], correction_of(rest[len(NEUTRAL):])
        y = []
        clocks = self._clocks(T_SCALE * xk[0], T_SCALE * xk1[0], dur, ca)
        for j, clock in enumerate(clocks):
            d = clock - c[j]
            y.append(table[0][:, j] + d * (table[1][:, j] + 0.5 * d * table[2][:, j]))
        y, _ = self._sun_scaled(y, clocks, ratio, sun, ca)
        jump, _ = self._node_jumps(xk[1], dur, start, stop_on, y[2], y[3], ca, corr)
        ctx = SegmentContext(veh, {name: i for i, name in enumerate(tab.outputs)}, h, slope, grade_std, dur, jump, y[0],
                             y[1], camp, cap, self.settings.spill_smoothing_soc, ca, camp_min=camp_min, corr=corr)
        res, quantities = segment_equations(ctx, xk, uk, xk1)
        out = ca.vertcat(*res, quantities.soc_arr_hi - xk1[4])
        lam = ca.SX.sym("lam", out.numel())
        args = [z, q, c, *table]
        return (ca.Function("segment", args, [out]),
                ca.Function("segment_jac", args, [out, ca.jacobian(out, z)]),
                ca.Function("segment_hess", args + [lam], [ca.triu(ca.hessian(ca.dot(lam, out), z)[0])]))

    def _segment_variables(self) -> np.ndarray:
        """(2 NX + NU, n): the NLP variables of each segment's ``z``."""
        k = np.arange(self.n)
        return np.vstack([(NX + NU) * k + i for i in range(2 * NX + NU)])

    def _segment_inputs(self, X: ca.MX, P: ca.MX, order: int) -> list:
        """The mapped segment functions' inputs (all but ``lam``) from the NLP's x and p,
        with the tables' derivatives up to ``order`` (the rest left at zero: the
        residuals need none, their Jacobian the slope)."""
        n, tab = self.n, self.tables
        n_stop = len(self._stops)
        Z = ca.reshape(X[self._segment_variables().ravel(order="F").tolist()], 2 * NX + NU, n)
        at = self._parameter_slices()
        row = lambda name: P[at[name]].T  # noqa: E731 (one per segment)
        each = lambda name: [ca.repmat(P[i], 1, n) for i in range(at[name].start, at[name].stop)]  # noqa: E731
        dur, start_mask = row("dur"), row("start_mask")
        stop_on = ca.mtimes(row("stop_active"), ca.DM(self._stop_select()))
        Q = ca.vertcat(row("h"), row("slope"), ca.DM(self.grid.seg_grade_std).T, dur, start_mask, stop_on,
                       *each("camp_step"), row("cap"), *each("camp_min"), row("night_ratio"), *each("sun"),
                       *each("correction"))
        t = T_SCALE * X[self._ix["t"].tolist()].T
        C = ca.vertcat(*self._clocks(t[:, :n], t[:, 1:], dur, ca))
        # Table points: every segment's row at departure and arrival, each stop's row at
        # its node's arrival and departure; then per segment its four (zero where no stop).
        k_idx = [k for _, k in self._stops]
        clocks = ca.horzcat(C[0, :], C[1, :], C[2, k_idx], C[3, k_idx])
        values = [self._lookups[d](clocks) for d in range(order + 1)]
        zero = 2 * n + 2 * n_stop
        stop_col = np.full(n, zero)
        stop_col[k_idx] = np.arange(n_stop)
        cols = np.vstack([np.arange(n), n + np.arange(n), np.where(stop_col < zero, 2 * n + stop_col, zero),
                          np.where(stop_col < zero, 2 * n + n_stop + stop_col, zero)]).ravel(order="F").tolist()
        Y = [ca.horzcat(v, ca.DM.zeros(v.shape[0], 1))[:, cols] for v in values]
        Y += [ca.DM.zeros(len(tab.outputs), 4)] * (3 - len(Y))  # one segment's worth: the map repeats it
        return [Z, Q, C, *Y]

    def _jacobian_pattern(self, block: ca.Sparsity) -> tuple[ca.Sparsity, list]:
        """The constraint Jacobian's sparsity and, per nonzero, its place among the
        mapped segment Jacobians' nonzeros."""
        n, nb = self.n, block.nnz()
        rb, cb = (np.array(a) for a in block.get_triplet())
        k, j = np.repeat(np.arange(n), nb), np.tile(np.arange(nb), n)
        rows, cols = N_SEG_G * k + rb[j], self._segment_variables()[cb[j], k]
        keep = (rb[j] < N_SEG_G) | (k == n - 1)  # the SoC maximum on arrival: last node only
        rows, cols, src = rows[keep], cols[keep], (k * nb + j)[keep]
        order = np.lexsort((rows, cols))
        return ca.Sparsity.triplet(self.n_g, self.n_x, rows[order].tolist(), cols[order].tolist()), src[order].tolist()

    def _hessian_pattern(self, block: ca.Sparsity) -> tuple[ca.Sparsity, ca.DM]:
        """The Lagrangian Hessian's sparsity (upper triangle) and the 0/1 matrix summing
        the mapped segment Hessians' nonzeros into it (neighbours share a node)."""
        n, nb = self.n, block.nnz()
        rb, cb = (np.array(a) for a in block.get_triplet())
        k, j = np.repeat(np.arange(n), nb), np.tile(np.arange(nb), n)
        var = self._segment_variables()
        key = var[cb[j], k] * self.n_x + var[rb[j], k]  # column-major, so sorted keys are CCS order
        unique, place = np.unique(key, return_inverse=True)
        sp = ca.Sparsity.triplet(self.n_x, self.n_x, (unique % self.n_x).tolist(), (unique // self.n_x).tolist())
        total = ca.Sparsity.triplet(len(unique), n * nb, place.tolist(), np.arange(n * nb).tolist())
        return sp, ca.DM(total, 1.0)

    def _build(self):
        n, s = self.n, self.settings
        # The tables' rows at the points the segments read (every segment's at departure
        # and arrival, each stop's at its arrival and departure): the lookups' own.
        stop_rows = [self.tables.stop_row(j) for j, _ in self._stops]
        rows = np.concatenate([np.arange(n), np.arange(n), np.tile(np.asarray(stop_rows, dtype=int), 2)])
        self._lookups = [TableLookup(f"env_table_d{order}", lambda: self.tables, rows, order, len(self.tables.outputs))
                         for order in range(3)]
        residual, jacobian, hessian = compiled(list(self._segment_functions()), "race_segment")

        X = ca.MX.sym("x", self.n_x)
        P = ca.MX.sym("p", self._parameter_slices()["correction"].stop)
        constraints = lambda R: ca.vertcat(ca.vec(R[:N_SEG_G, :]), R[N_SEG_G, n - 1])  # noqa: E731 (last: SoC max)
        g_all = constraints(residual.map(n)(*self._segment_inputs(X, P, 0)))
        eps = ca.vertcat(X[self._ix["eps_lo"]], X[self._ix["eps_hi"]])
        # The small reward for the SoC left at the finish (a parameter: 0 but in a
        # polish, see :meth:`polish`) removes the degeneracy where
        # charge has no use (a short last day at the limits): without it simultaneous
        # drive and brake (and, before eq. 8a was an equality, drag the car does not have)
        # burn the surplus for nothing, and the plan's SoC there parts from the car's.
        objective = (X[self._ix["t"][-1]] + s.slack_penalty * ca.sum1(eps)
                     - P[self._parameter_slices()["soc_reward"].start] * X[self._ix["soc"][-1]])
        nlp = {"x": X, "p": P, "f": objective, "g": g_all}
        # IPOPT's derivatives from the segments' own (AD through the mapped graph and the
        # spline cost several times more per iteration): blocks scattered into place.
        R, Jb = jacobian.map(n)(*self._segment_inputs(X, P, 1))
        jac_sp, jac_src = self._jacobian_pattern(jacobian.sparsity_out(1))
        J = ca.MX(jac_sp, Jb.nz[jac_src])
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", self.n_g)
        lam = ca.vertcat(ca.reshape(lam_g[:N_SEG_G * n], N_SEG_G, n),
                         ca.horzcat(ca.DM.zeros(1, n - 1), lam_g[N_SEG_G * n]))
        hess_sp, hess_sum = self._hessian_pattern(hessian.sparsity_out(0))
        Hb = hessian.map(n)(*self._segment_inputs(X, P, 2), lam)
        H = ca.MX(hess_sp, ca.mtimes(hess_sum, Hb.nz[:]))
        derivatives = {
            "jac_g": ca.Function("nlp_jac_g", [X, P], [constraints(R), J], ["x", "p"], ["g", "jac_g_x"]),
            "hess_lag": ca.Function("nlp_hess_l", [X, P, lam_f, lam_g], [H], ["x", "p", "lam_f", "lam_g"],
                                    ["triu_hess_gamma_x_x"]),
        }
        ipopt: dict[str, Any] = {
            "print_level": 0,
            "sb": "yes",
            "max_iter": s.max_iterations,
            "tol": s.tolerance,
            "acceptable_tol": 1e-6,
            "mu_strategy": "adaptive",
            "bound_push": 1e-6,
            "bound_frac": 1e-6,
            "linear_solver": "mumps",
            # MUMPS's workspace beyond its estimate (default 1000 %): the banded KKT needs
            # little, and allocating (and zeroing) ten times that cost ~10 % per iteration.
            "mumps_mem_percent": 10,
        }
        opts: dict[str, Any] = {"print_time": False, "calc_lam_p": False, "no_nlp_grad": True, "ipopt": ipopt,
                                **derivatives}
        self._opts_cold = opts
        self._solver = ca.nlpsol("race", "ipopt", nlp, opts)
        # Warm starts keep the last point this close to its bounds: at 1e-6 (TOOL-FACTS) the
        # 31 re-plans of a closed-loop race took 695 iterations, at 1e-9 438 (1e-12: the same).
        # The LOQO barrier oracle needs no extra solves for its mu (the default quality
        # function takes several an iteration): the 29 recorded warm re-plans of a race at
        # 5 km took 376 iterations and 8.3 s instead of 520 and 13 s, their optima within
        # 9 s of racing of the default's. (A cold solve it slows: 391 iterations, not 278.)
        push = 1e-9
        self._opts_warm = {**opts, "ipopt": {**ipopt, "warm_start_init_point": "yes", "mu_init": 1e-4,
                                              "mu_oracle": "loqo",
                                              "warm_start_bound_push": push, "warm_start_bound_frac": push,
                                              "warm_start_slack_bound_push": push, "warm_start_mult_bound_push": push}}
        self._nlp = nlp
        self._solver_warm = None

    def _warm_solver(self):
        self.build_nlp()
        if self._solver_warm is None:
            self._solver_warm = ca.nlpsol("race_warm", "ipopt", self._nlp, self._opts_warm)
        return self._solver_warm

    def start_soc_state(self, initial: InitialState) -> float:
        """The NLP's SoC state at the start for the SoC the car has (``initial.soc``):
        less the overnight charge the ramp will still release after the start clock
        (a plan that starts at 08:00 has the night's charge in the pack already)."""
        k0 = initial.node
        setup = self.setup(initial)
        t_dep = np.array([initial.clock_s + setup.dur[k0]])
        row = np.array([k0])
        ramp = self.tables.evaluate(row, t_dep)[:, self.tables.output_index("night")]
        nu = self._night_factor(setup, row, t_dep)
        return initial.soc - float(self._exact_lag(row, t_dep, nu * ramp, nu)[0]) / self._e_pack(setup)

    def _night_factor(self, setup: Setup, segments, clock_s) -> np.ndarray:
        """The learned gain and the nowcast's factor on the night columns of ``segments``
        read at ``clock_s``."""
        close, gain = setup.sun[3], setup.sun[4]
        near = night_window(np.asarray(clock_s, dtype=float), close, self.settings.night_step_s,
                            self.settings.night_ramp_s, np)
        return gain * (1.0 + (setup.night_ratio[segments] - 1.0) * near)

    def bounds(self, initial: InitialState, x_ref: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Variable bounds; nodes and controls behind the start are fixed at ``x_ref``."""
        grid, veh, ix, k0 = self.grid, self.vehicle, self._ix, initial.node
        lb, ub = np.full(self.n_x, -np.inf), np.full(self.n_x, np.inf)
        v_min = self.settings.min_speed_kmh / 3.6
        v_lim = grid.node_limit_ms
        lb[ix["t"]], ub[ix["t"]] = initial.clock_s / T_SCALE, self.end_clock_s / T_SCALE
        for j, node in enumerate(grid.stop_nodes):
            if node > k0 or (node == k0 and not initial.stop_done):
                ub[ix["t"][node]] = min(ub[ix["t"][node]], self.stop_close_clock_s[j] / T_SCALE)
        lb[ix["E"]] = np.minimum(v_min, v_lim) ** 2 / 2 / E_SCALE
        ub[ix["E"]] = v_lim**2 / 2 / E_SCALE
        lb[ix["soc"]], ub[ix["soc"]] = -1.0, 2.0
        lb[ix["eps_lo"]], lb[ix["eps_hi"]] = 0.0, 0.0
        lb[ix["ap"]], ub[ix["ap"]] = 0.0, veh.motor.max_acceleration_m_s2
        lb[ix["am"]], ub[ix["am"]] = -veh.motor.max_deceleration_m_s2, 0.0
        scale = max(1.0, (self.correction or veh.correction).drag_scale)  # room for a learned drag
        f_max = (scale * aero_drag_coefficient(veh, 1.4, correction=CorrectionConfig())
                 * (veh.max_speed_ms + 40.0) ** 2 / F_SCALE)
        if veh.body.yaw_table is not None:  # the largest drag area, and room for the crosswind's pressure
            f_max = scale * 2.0 * 0.5 * 1.4 * max_drag_area_m2(veh) * (veh.max_speed_ms + 40.0) ** 2 / F_SCALE
        lb[ix["fd"]], ub[ix["fd"]] = -f_max, f_max
        lb[ix["t"][k0]] = ub[ix["t"][k0]] = initial.clock_s / T_SCALE
        lb[ix["soc"][k0]] = ub[ix["soc"][k0]] = self.start_soc_state(initial)
        lb[ix["eps_lo"][k0]] = ub[ix["eps_lo"][k0]] = 0.0
        if initial.speed_ms is not None:
            e0 = float(np.clip(initial.speed_ms, np.sqrt(2 * E_SCALE * lb[ix["E"][k0]]), v_lim[k0])) ** 2 / 2 / E_SCALE
            lb[ix["E"][k0]] = ub[ix["E"][k0]] = e0
        if k0 > 0:
            behind = np.arange((NX + NU) * k0)  # nodes 0..k0-1 and their segments
            ref = self._behind_reference(initial) if x_ref is None else x_ref
            lb[behind] = ub[behind] = ref[behind]
        return lb, ub

    def _behind_reference(self, initial: InitialState) -> np.ndarray:
        """Harmless values for the fixed part behind the start (its constraints are off)."""
        x = np.zeros(self.n_x)
        ix = self._ix
        x[ix["t"]] = initial.clock_s / T_SCALE
        x[ix["E"]] = (15.0**2) / 2 / E_SCALE
        x[ix["soc"]] = self.start_soc_state(initial)
        return x

    def constraint_bounds(self, setup: Setup, start_soc: float | None = None,
                          floor_backoff: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Constraint bounds; the segments behind the start are switched off, and a
        measured SoC above soc_max at the start is allowed (the pack is what it is).
        ``floor_backoff`` (SoC, per node) raises the minimum of eq. 13 at each node
        (constraint tightening, strategist.controller.risk)."""
        lbg, ubg = self._lbg.copy(), self._ubg.copy()
        if floor_backoff is not None:
            rows = N_SEG_G * np.arange(self.n) + ROW["soc_min"]  # eq. 13's minimum on arrival at node k + 1
            lbg[rows] += np.asarray(floor_backoff, dtype=float)[1:]
        off = np.arange(N_SEG_G * setup.k0)
        lbg[off], ubg[off] = -np.inf, np.inf
        if start_soc is not None:
            row = N_SEG_G * setup.k0 + ROW["soc_max"]  # maximum on leaving the start node
            ubg[row] = max(ubg[row], start_soc + 1e-6)
        return lbg, ubg

    # ------------------------------------------------------------------ numpy side
    def evaluate(self, x: np.ndarray, setup: Setup):
        """The NLP's equations at a point, in NumPy: residuals (N_SEG_G, N), the segments'
        quantities (:class:`~strategist.nlp.segment.SegmentQuantities`), the stop energies (J)
        and the night columns' factor."""
        ix, n = self._ix, self.n
        X = np.stack([x[ix[k][:n]] for k in ("t", "E", "soc", "eps_lo", "eps_hi")])
        X1 = np.stack([x[ix[k][1:]] for k in ("t", "E", "soc", "eps_lo", "eps_hi")])
        U = np.stack([x[ix[k]] for k in ("ap", "am", "fd")])
        t_arr = T_SCALE * x[ix["t"]]
        dep, arr, stop_arr, stop_dep = self._clocks(t_arr[:-1], t_arr[1:], setup.dur, np)
        rows = np.arange(n)
        y0, y1 = self.tables.evaluate(rows, dep).T, self.tables.evaluate(rows, arr).T
        # Stop rows at stop nodes only; zeros elsewhere (no charge there).
        k_idx = [k for _, k in self._stops]
        stop_rows = np.array([self.tables.stop_row(j) for j, _ in self._stops], dtype=int)
        z0, z1 = np.zeros_like(y0), np.zeros_like(y1)
        z0[:, k_idx] = self.tables.evaluate(stop_rows, stop_arr[k_idx]).T
        z1[:, k_idx] = self.tables.evaluate(stop_rows, stop_dep[k_idx]).T
        (y0, y1, z0, z1), night_scale = self._sun_scaled([y0, y1, z0, z1], [dep, arr, stop_arr, stop_dep],
                                                         setup.night_ratio, setup.sun, np)
        stop_on = np.asarray(setup.stop_active, dtype=float) @ self._stop_select()
        corr = correction_of(setup.correction)
        jump, stored = self._node_jumps(x[ix["E"]][:n], setup.dur, setup.start_mask, stop_on, z0, z1, np, corr)
        # Reported: the sun's charge at the stop (the night ramp's share running through a
        # morning stop is the camp's, reported there).
        i_night = self.tables.output_index("night")
        stored = (stored - (z1[i_night] - z0[i_night]))[k_idx]
        ctx = SegmentContext(self.vehicle, {name: i for i, name in enumerate(self.tables.outputs)}, setup.h,
                             setup.slope, self.grid.seg_grade_std, setup.dur, jump, y0, y1, setup.camp_step, setup.cap,
                             self.settings.spill_smoothing_soc, np, camp_min=setup.camp_min, corr=corr)
        res, quantities = segment_equations(ctx, X, U, X1)
        return np.array(res), quantities, stored, night_scale

    def rollout_speeds(self, speed_ms, initial: InitialState) -> Rollout:
        """Run node speeds through the NLP's equations from the start node (the initial
        guess of a cold solve): the clock and controls that give these speeds and the
        SoC they lead to. Nodes behind the start hold the initial clock and SoC."""
        v = np.asarray(speed_ms, dtype=float).copy()
        n, veh, ix = self.n, self.vehicle, self._ix
        setup = self.setup(initial)
        k0 = setup.k0
        if initial.speed_ms is not None:
            v[k0] = initial.speed_ms
        t = np.full(n + 1, initial.clock_s)
        t[k0 + 1:] = initial.clock_s + np.cumsum(setup.dur[k0:] + setup.h[k0:] / (0.5 * (v[k0:-1] + v[k0 + 1:])))
        x = self._behind_reference(initial)
        x[ix["t"]] = t / T_SCALE
        x[ix["E"][k0:]] = v[k0:] ** 2 / 2 / E_SCALE
        _, aux, _, _ = self.evaluate(x, setup)
        # Controls: the force that gives these speeds against drag, grade and rolling.
        drag = np.sign(aux.vbar - veh.body.wind_altitude_coefficient * aux.wind) * aux.drag_sq
        e = x[ix["E"]]
        need = ((e[1:] - e[:-1]) * E_SCALE / setup.h + drag / veh.body.mass_kg
                + grade_and_rolling_accel(setup.slope, veh, aux.mean_v, correction_of(setup.correction)))
        sel = slice(k0, None)
        x[ix["ap"][sel]], x[ix["am"][sel]] = np.maximum(need, 0.0)[sel], np.minimum(need, 0.0)[sel]
        x[ix["fd"][sel]] = (drag / F_SCALE)[sel]
        # SoC: the NLP's recursion, node by node (d_soc does not depend on the SoC; the
        # spill of a full pack does, so this runs node after node).
        _, aux, _, _ = self.evaluate(x, setup)
        jump = aux.q_dep + aux.spill_dep - x[ix["soc"]][:-1]
        soc0 = self.start_soc_state(initial)
        soc = np.full(n + 1, soc0)
        width, soc_max = self.settings.spill_smoothing_soc, veh.battery.soc_max
        for k in range(k0, n):
            raw = soc[k] + jump[k]
            dep = raw - softplus(raw + aux.lead_dep[k] - setup.cap[k], width, np)
            arr = dep + aux.d_soc[k]
            soc[k + 1] = arr - softplus(arr + aux.arrival_lead[k] - soc_max, width, np)
        x[ix["soc"]] = soc
        return self.rollout(x, setup)

    def rollout(self, x: np.ndarray, setup: Setup) -> Rollout:
        """Physical quantities of a point ``x`` (a solution or a guess)."""
        ix, n = self._ix, self.n
        res, aux, stored, night_scale = self.evaluate(x, setup)
        e_pack = self._e_pack(setup)
        t = T_SCALE * x[ix["t"]]
        soc = x[ix["soc"]]
        rows = np.arange(n)
        if setup.camp_step > 0.5:  # with the next-row correction the lag on arrival is row k+1's
            nxt = np.minimum(rows + 1, n - 1)
            night_next = self.tables.evaluate(nxt, t[1:])
            nu = self._night_factor(setup, nxt, t[1:])
            lag_arr = self._exact_lag(nxt, t[1:], nu * night_next[:, self.tables.output_index("night")], nu) / e_pack
        else:
            lag_arr = self._exact_lag(rows, t[1:], aux.night1, night_scale) / e_pack
        lag_dep = self._exact_lag(rows, aux.t_dep, aux.night0, night_scale) / e_pack
        # On arrival, the spill as the car makes it: at the camp itself (the NLP's spill
        # sees the night on the centred step, a node just before the camp would otherwise
        # show a spill the car has not made yet, and one just after it part of one).
        before = soc[1:] + aux.spill_arr + lag_arr
        width = self.settings.spill_smoothing_soc
        arrival = before - softplus(before + aux.after_drain - self.vehicle.battery.soc_max, width, np)
        v = np.concatenate([aux.v0, aux.v1[-1:]])
        bc = lambda a: np.broadcast_to(a, (n,)).copy()  # noqa: E731
        return Rollout(clock_s=t, speed_ms=v, soc=np.concatenate([[soc[0]], arrival]),
                       soc_departure=aux.q_dep + lag_dep, soc_state=soc, accel_plus=x[ix["ap"]],
                       accel_minus=x[ix["am"]], drag_n=x[ix["fd"]] * F_SCALE, solar_power_w=aux.p_solar,
                       battery_power_w=aux.p_batt, motor_power_w=aux.p_motor, night_energy_j=aux.d_night,
                       stop_energy_j=np.asarray(stored, dtype=float), wind_along_ms=bc(aux.wind),
                       air_density=bc(aux.rho), spill=np.asarray(aux.spill, dtype=float).copy())

    def _exact_lag(self, segments, clock_s, night_ramp_j, scale=1.0) -> np.ndarray:
        """Overnight energy the car has at ``clock_s`` but the ramped dynamics have not
        released yet, with the charge arriving in one step at the camp (for reports; the
        NLP's bounds use near-steps of width ``night_step_s``), J. ``night_ramp_j`` is
        the ramp's column as the segments see it, ``scale`` times the tables' (a
        nowcast's night, :meth:`_sun_scaled`)."""
        tab = self.tables
        step = (np.asarray(clock_s)[:, None] >= tab.night_clock_s[None, :]).astype(float)
        return scale * np.sum(tab.night_energy_j[segments] * step, axis=1) - night_ramp_j

    def pack(self, r: Rollout) -> np.ndarray:
        x = np.zeros(self.n_x)
        ix = self._ix
        x[ix["t"]] = r.clock_s / T_SCALE
        x[ix["E"]] = r.speed_ms**2 / 2 / E_SCALE
        x[ix["soc"]] = r.soc_state
        x[ix["ap"]], x[ix["am"]], x[ix["fd"]] = r.accel_plus, r.accel_minus, r.drag_n / F_SCALE
        bat = self.vehicle.battery
        # Slack that makes the point satisfy the SoC bounds.
        x[ix["eps_lo"]] = np.maximum(bat.soc_min - r.soc, 0.0)
        x[ix["eps_hi"]] = np.maximum(np.concatenate([r.soc_departure, r.soc[-1:]]) - bat.soc_max, 0.0)
        return x

    # ------------------------------------------------------------------ solve
    def _coarse_ocp(self) -> tuple[RaceOCP, np.ndarray] | None:
        """On a fine grid, this NLP on a grid of about COARSE_STEP_M (a subset of these
        nodes, the same tables' rows), and its nodes' indices here; None on a grid that
        coarse already."""
        factor = int(round(COARSE_STEP_M / max(self.grid.step_m, 1.0)))
        if factor < 2:
            return None
        grid, nodes, rows = self.grid.coarsened(factor)
        ocp = RaceOCP(grid, self.tables.with_segment_rows(rows), self.vehicle, self.settings,
                      end_clock_s=self.end_clock_s, stop_close_clock_s=self.stop_close_clock_s, sun_rows=rows)
        return ocp, nodes

    def _coarse_solution(self, initial: InitialState, guess_speed_ms, max_wall_time_s=None) -> OCPSolution | None:
        """A cold solve of the coarse NLP from the same start (None without one)."""
        if self._coarse is None:
            return None
        ocp, nodes = self._coarse
        ocp.sun, ocp.correction = self.sun, self.correction
        k = int(np.searchsorted(nodes, initial.node, side="right") - 1)
        distance = initial.distance_m
        if distance is None and nodes[k] != initial.node:
            distance = float(self.grid.node_m[initial.node])
        guess = None if guess_speed_ms is None else np.asarray(guess_speed_ms, dtype=float)[nodes]
        return ocp.solve_race(replace(initial, node=k, distance_m=distance), guess, max_wall_time_s=max_wall_time_s)

    def solve_race(self, initial: InitialState, guess_speed_ms=None, *, max_wall_time_s: float | None = None,
                   floor_backoff: np.ndarray | None = None) -> OCPSolution:
        """A cold solve in two stages.

        First with hard SoC bounds (no slack) and the overnight charge smoothed in the
        bounds too: a smooth problem IPOPT solves from afar, and one it can declare
        infeasible. Then, warm-started from it, the full problem: slacks allowed (eq.
        12-14) and the overnight charge at the camp in the bounds (a steep but local
        correction). Iterations and solve times are the sums of both. If no plan keeps
        the SoC bounds, the answer is 'infeasible' with the violations where IPOPT
        found the problem least infeasible.

        On a fine grid the guess is first improved by the same solve on the coarse grid
        (its optimal speeds, interpolated): from the cruise guess IPOPT spends most of
        its iterations finding the shape of the plan, which costs a third as much there.
        Its iterations and time are counted in the totals too. ``floor_backoff`` raises
        the SoC floor in every stage but the coarse guess (see :meth:`solve`).
        """
        solve = functools.partial(self.solve, floor_backoff=floor_backoff)
        coarse = self._coarse_solution(initial, guess_speed_ms, max_wall_time_s)
        if coarse is not None and coarse.status == "optimal" and self._coarse is not None:
            v = np.interp(self.grid.node_m, self._coarse[0].grid.node_m, coarse.rollout.speed_ms)
            guess_speed_ms = np.minimum(v, self.grid.node_limit_ms)
        first = solve(initial, guess_speed_ms, camp_step=0.0, hard_soc=True, max_wall_time_s=max_wall_time_s)
        if first.status != "optimal":
            # Not solved, or no plan within the SoC bounds: the slack version (eq. 12-14)
            # finds the least violating plan, which says where the bounds break and is
            # still the best the car can do. Its iterations are capped: if it does not
            # settle, the hard solve's answer stands.
            fallback = solve(initial, guess_speed_ms, camp_step=0.0, max_wall_time_s=max_wall_time_s,
                                  max_iter=SLACK_FALLBACK_MAX_ITER)
            fallback.iterations += first.iterations
            fallback.solve_time_s += first.solve_time_s
            if fallback.status not in ("optimal", "slack"):
                return first
            first = fallback
        if first.status == "optimal" and self._camp_dips(first.x, initial):
            # The middle stage: the minimum held at the camps too, the night still smooth.
            middle = solve(initial, warm=first, camp_step=0.0, hard_soc=True, camp_min=1.0,
                                max_wall_time_s=max_wall_time_s)
            if middle.status == "optimal":
                middle.iterations += first.iterations
                middle.solve_time_s += first.solve_time_s
                first = middle
        second = solve(initial, warm=first, camp_step=1.0, max_wall_time_s=max_wall_time_s)
        if second.status == "slack" and first.status == "optimal":
            # Warm from the smoothed night, IPOPT can stall in a corner where the camp's
            # minimum and the spill of the night's charge meet (October, a full pack): the
            # same stage started cold from stage one's speeds finds the feasible plan.
            retry = solve(initial, first.rollout.speed_ms, camp_step=1.0, max_wall_time_s=max_wall_time_s)
            retry.iterations += second.iterations
            retry.solve_time_s += second.solve_time_s
            if retry.status == "optimal":
                second = retry
        if second.status not in ("optimal", "slack"):
            return first
        second.stats["stages"] = [(first.return_status, first.iterations), (second.return_status, second.iterations)]
        second.iterations += first.iterations
        second.solve_time_s += first.solve_time_s
        if coarse is not None:
            second.stats["coarse"] = (coarse.status, coarse.iterations)
            second.iterations += coarse.iterations
            second.solve_time_s += coarse.solve_time_s
        return self.polish(initial, second, max_wall_time_s=max_wall_time_s, floor_backoff=floor_backoff)

    def _camp_dips(self, x: np.ndarray, initial: InitialState) -> bool:
        """Whether a point (stage one's) goes below the SoC minimum at a camp inside a
        segment, with the night smoothed: only then is the middle stage worth solving."""
        setup = self.setup(initial, camp_step=0.0, camp_min=1.0)
        res, _, _, _ = self.evaluate(x, setup)
        eps = x[self._ix["eps_lo"]][1:]
        return bool(np.any(res[ROW["soc_min"]][setup.k0:] + eps[setup.k0:] < self.vehicle.battery.soc_min - 1e-6))

    def polish(self, initial: InitialState, sol: OCPSolution, *, max_wall_time_s: float | None = None,
               floor_backoff: np.ndarray | None = None) -> OCPSolution:
        """Where the plan finishes with charge to spare (its SoC has no use there: a short
        last day at the speed limits), re-solve it warm with a small reward for the SoC
        left (``final_soc_reward_h``): simultaneous drive and brake would otherwise burn
        the surplus in the plan (not in the car), and its SoC part from the forward
        simulation (0.18 at the finish, Oct 2023 under clouds, when eq. 8 was still
        relaxed). Not done where the SoC binds at the finish, where it would only cost
        iterations. Counts its iterations and time into the result."""
        bat, reward = self.vehicle.battery, self.settings.final_soc_reward_h
        floor = bat.soc_min + (0.0 if floor_backoff is None else float(floor_backoff[-1]))
        surplus = sol.rollout.soc[-1] >= floor + 0.01
        if reward <= 0 or sol.status not in ("optimal", "slack") or not surplus:
            return sol
        better = self.solve(initial, warm=sol, camp_step=1.0, soc_reward=reward,
                            max_wall_time_s=max_wall_time_s, floor_backoff=floor_backoff)
        if better.status != sol.status:
            return sol
        better.iterations += sol.iterations
        better.solve_time_s += sol.solve_time_s
        better.stats["stages"] = sol.stats.get("stages", []) + [("polish", better.stats.get("iter_count"))]
        return better

    def tighten(self, initial: InitialState, sol: OCPSolution, floor_backoff: np.ndarray, *,
                max_wall_time_s: float | None = None) -> OCPSolution:
        """``sol`` re-solved (warm) with the SoC floor raised by ``floor_backoff`` at each
        node (SoC, shape (N+1,)), its finish reward kept."""
        out = self.solve(initial, warm=sol, camp_step=1.0, soc_reward=sol.soc_reward, max_wall_time_s=max_wall_time_s,
                         floor_backoff=floor_backoff)
        out.iterations += sol.iterations
        out.solve_time_s += sol.solve_time_s
        return out

    def replan_warm(self, initial: InitialState, last: OCPSolution, *, max_wall_time_s: float | None = None,
                    floor_backoff: np.ndarray | None = None) -> OCPSolution:
        """A re-plan from ``initial`` warm-started from the last solution, with the full
        night (stage two's problem), then polished where it finishes with charge to spare.
        Where the last solution was itself polished its reward is kept in the one solve:
        a re-plan that drops it and polishes again spent about a third of its iterations
        on the second solve (October under clouds: 17 + 9, 13 + 8)."""
        sol = self.solve(initial, warm=last, camp_step=1.0, soc_reward=last.soc_reward,
                         max_wall_time_s=max_wall_time_s, floor_backoff=floor_backoff)
        if last.soc_reward > 0 or floor_backoff is not None:
            return sol
        return self.polish(initial, sol, max_wall_time_s=max_wall_time_s)

    def soc_violations(self, x: np.ndarray, setup: Setup) -> tuple[np.ndarray, np.ndarray]:
        """How far below soc_min (on arrival) and above soc_max (on leaving) the car's
        SoC is at each node of a point ``x``, slacks left out; shapes (N+1,). Nodes
        behind the start count as zero."""
        res, aux, _, _ = self.evaluate(x, setup)
        bat, ix, k0 = self.vehicle.battery, self._ix, setup.k0
        lo = np.zeros(self.n + 1)
        hi = np.zeros(self.n + 1)
        lo[1:] = np.maximum(bat.soc_min - (res[ROW["soc_min"]] - x[ix["eps_lo"]][1:]), 0.0)
        hi[:-1] = np.maximum((res[ROW["soc_max"]] + x[ix["eps_hi"]][:-1]) - bat.soc_max, 0.0)
        hi[-1] = max(aux.soc_arr_hi[-1] - bat.soc_max, 0.0)
        lo[: k0 + 1] = 0.0
        hi[:k0] = 0.0
        return lo, hi

    def solve(self, initial: InitialState, guess_speed_ms=None, *, warm: OCPSolution | None = None,
              camp_step: float = 1.0, hard_soc: bool = False, max_wall_time_s: float | None = None,
              soc_reward: float = 0.0, camp_min: float = 0.0, max_iter: int | None = None,
              floor_backoff: np.ndarray | None = None) -> OCPSolution:
        """Solve from ``initial``; start from ``warm`` (primal and multipliers of an
        earlier solution of this NLP) or from the rollout of ``guess_speed_ms`` (node
        speeds). ``hard_soc`` fixes the slacks at zero (the SoC bounds are then
        constraints IPOPT may report infeasible)."""
        setup = self.setup(initial, camp_step, soc_reward=soc_reward, camp_min=camp_min)
        if warm is not None:
            x_ref = self.shift_warm_start(warm.x, initial, setup, warm.start)
        else:
            if guess_speed_ms is None:
                guess_speed_ms = np.minimum(self.grid.node_limit_ms, 60 / 3.6)
            x_ref = self._cold_guess(guess_speed_ms, initial)
        behind = np.arange((NX + NU) * setup.k0)
        x_ref[np.intersect1d(behind, np.concatenate([self._ix["eps_lo"], self._ix["eps_hi"]]))] = 0.0
        lbx, ubx = self.bounds(initial, x_ref)
        if hard_soc:
            ubx[self._ix["eps_lo"]] = ubx[self._ix["eps_hi"]] = 0.0
        lbg, ubg = self.constraint_bounds(setup, initial.soc, floor_backoff)
        args = dict(x0=np.clip(x_ref, lbx, ubx), lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg, p=self.parameters(setup))
        if warm is not None:
            solver = self._warm_solver()
            args.update(lam_x0=warm.lam_x, lam_g0=warm.lam_g)
        else:
            self.build_nlp()
            solver = self._solver
        if max_wall_time_s is not None or max_iter is not None:
            solver = self._limited_solver(warm is not None, max_wall_time_s, max_iter)
        t0 = time.perf_counter()
        res = solver(**args)
        wall = time.perf_counter() - t0
        stats = solver.stats()
        x = np.asarray(res["x"]).ravel()
        ret = stats.get("return_status", "unknown")
        sol = OCPSolution(
            status="", return_status=ret, iterations=int(stats.get("iter_count", -1)), solve_time_s=wall,
            objective=float(res["f"]), rollout=self.rollout(x, setup), slack_lo=x[self._ix["eps_lo"]],
            slack_hi=x[self._ix["eps_hi"]], x=x, lam_x=np.asarray(res["lam_x"]).ravel(),
            lam_g=np.asarray(res["lam_g"]).ravel(),
            stats={k: stats[k] for k in stats if k.startswith("t_wall") or k in ("iter_count", "return_status")},
        )
        sol.status = self._classify(ret, sol)
        sol.violation_lo, sol.violation_hi = self.soc_violations(x, setup)
        sol.soc_reward = float(soc_reward)
        sol.floor_backoff = floor_backoff
        sol.start = initial
        return sol

    def _cold_guess(self, speed_ms, initial: InitialState) -> np.ndarray:
        """A cold solve's starting point: the rollout of the node speeds ``speed_ms`` with
        its SoC held inside the bounds (no slack). A constant cruise charges past soc_max
        wherever the pack is full unless it spills (the rollout spills what a full pack
        cannot take); below the minimum it would still run flat. Held inside, only the
        charge equations of those stretches are off, which IPOPT repairs in far fewer
        iterations than it takes to pull whole stretches of SoC back inside their
        bounds (stage one at 3 km: 95 -> 53; at 1 km: 203 -> 87)."""
        x = self.pack(self.rollout_speeds(speed_ms, initial))
        bat, ix = self.vehicle.battery, self._ix
        x[ix["soc"]] = np.clip(x[ix["soc"]], bat.soc_min, bat.soc_max)
        x[ix["eps_lo"]] = x[ix["eps_hi"]] = 0.0
        return x

    def shift_warm_start(self, x_old: np.ndarray, initial: InitialState, setup: Setup,
                         old_start: InitialState | None = None) -> np.ndarray:
        """The previous solution moved onto the measured start: its clock and SoC from
        the start node on shifted by the difference between the plan and the measured
        state, so the old trajectory satisfies the new dynamics again (the charge
        equation is additive in SoC; the sun shifts only a little with the clock).
        ``old_start``: where the previous solution was solved from (None: behind this
        start, its control stop here still ahead of it)."""
        ix, k0 = self._ix, setup.k0
        x = x_old.copy()
        t_old = T_SCALE * x_old[ix["t"]]
        # Where the old plan left the start node (after its stop there, unless it started
        # there with the stop done: a re-plan parked at a stop, one a few seconds later),
        # and where the car really leaves it.
        here = old_start if old_start is not None and old_start.node == k0 else None
        old_setup = self.setup(InitialState(clock_s=t_old[k0], soc=float(x_old[ix["soc"][k0]]), node=k0,
                                            stop_done=here is not None and here.stop_done))
        old_dep = t_old[k0] + old_setup.dur[k0]
        new_dep = initial.clock_s + setup.dur[k0]
        x[ix["t"][k0 + 1:]] += (new_dep - old_dep) / T_SCALE
        x[ix["t"][k0]] = initial.clock_s / T_SCALE
        # SoC: compare departures, the old plan's stop charge included.
        _, aux_old, _, _ = self.evaluate(x_old, old_setup)
        new_soc0 = self.start_soc_state(initial)
        x[ix["soc"][k0]] = new_soc0
        _, aux_new, _, _ = self.evaluate(x, setup)
        x[ix["soc"][k0 + 1:]] += aux_new.q_dep[k0] - aux_old.q_dep[k0]
        if initial.speed_ms is not None:
            x[ix["E"][k0]] = initial.speed_ms**2 / 2 / E_SCALE
        return x

    def _limited_solver(self, warm: bool, max_wall_time_s: float | None, max_iter: int | None):
        """A solver with IPOPT's wall-time and/or iteration limit (cached per limits)."""
        self.build_nlp()
        cache = self.__dict__.setdefault("_limited", {})
        key = (warm, None if max_wall_time_s is None else round(float(max_wall_time_s), 3), max_iter)
        if key not in cache:
            base = self._opts_warm if warm else self._opts_cold
            ipopt = dict(base["ipopt"])
            if max_wall_time_s is not None:
                ipopt["max_wall_time"] = float(max_wall_time_s)
            if max_iter is not None:
                ipopt["max_iter"] = int(max_iter)
            cache[key] = ca.nlpsol("race_limited", "ipopt", self._nlp, {**base, "ipopt": ipopt})
        return cache[key]

    def _classify(self, ret: str, sol: OCPSolution) -> str:
        if ret in ("Solve_Succeeded", "Solved_To_Acceptable_Level"):
            return "slack" if sol.max_slack > self.settings.slack_tolerance else "optimal"
        if ret in ("Infeasible_Problem_Detected", "Restoration_Failed", "Not_Enough_Degrees_Of_Freedom"):
            return "infeasible"
        if ret in ("Maximum_Iterations_Exceeded", "Maximum_CpuTime_Exceeded", "Maximum_WallTime_Exceeded"):
            return "iteration_limit"
        return "error"
