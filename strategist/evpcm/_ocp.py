"""The two optimal-control problems with free final time: range (3)-(10), travel time (24)-(31).

Transcription: direct multiple shooting on three phases, each cut into intervals on a
cosine grid (dense where phases meet), with the acceleration piecewise linear and
continuous inside a phase (it may jump where phases meet). Each interval is integrated
exactly (:func:`~._model.interval_step`: v is quadratic, x cubic and the energy the
exact integral of the degree-8 polynomial P of eq. 2), so every point the NLP visits is
a trajectory of eq. 4-6 and the only approximation is the control's shape.
Path constraints (9), (30) hold on the whole of every interval, not only at the nodes:
``0 <= v <= v_max`` on the Bernstein coefficients of the quadratic v (``v0``,
``v0 + a0 h / 2``, ``v1``) and ``e >= 0`` on those of the degree-9 polynomial e, which
contain the polynomials in their convex hull. (With the bound at the nodes only, IPOPT
lets e dip below zero inside an interval and regenerates it back before the next node;
the true optima end on an arc with e = 0: a coast for the range, regenerative braking
or a coast for the travel time on little energy.)

- Range (3)-(10): maximise x(T) with v(T) = 0, e(T) = 0. The phases are the parametric
  solution's accelerating ramp, cruise and braking ramp, their durations fixed as
  fractions of the free T (where to put them is otherwise a flat direction for IPOPT).
- Travel time (24)-(31): minimise T with x(T) = S. First with the guess's phase
  fractions, then with the three durations free (warm-started), so that switches of a
  bang-bang control (policies 42, 44) fall on phase boundaries.

Scaling: every unknown is divided by a reference taken from the guess (its final time,
distance, peak speed and largest acceleration; E0 for the energy), so that the NLP is
O(1) whether E0 is 1e2 or 1e9 J and T is seconds or hours. The guess is the closed form
(38)/(42) where it applies, else the parametric solution (19) or (45) (or, where (45)
cannot cover S on E0, the range solution cut at S), run through the same exact step, so
IPOPT starts from a trajectory of the model.

Every solve is repeated on a grid with every interval halved, started from the coarse
answer (a point of the finer NLP); the relative change of the objective is reported as
the discretisation error estimate.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..errors import InfeasibleError, StrategistError
from ._closed_form import closed_form_check
from ._ipopt import solve_nlp
from ._model import EVPCMVehicle, interval_step
from ._parametric import solve_range_parametric, solve_time_parametric, time_parametric_feasible
from ._simulate import PiecewiseLinearControl
from ._solution import EVPCMSolution

__all__ = ["solve_range_ocp", "solve_time_ocp", "DEFAULT_INTERVALS"]

DEFAULT_INTERVALS = (16, 32, 16)
"""Intervals per phase of the coarse grid (the reported solution is on twice as many)."""
MIN_PHASE_FRACTION = 1e-6
"""An empty phase of a guess is widened to this fraction of T (it must carry controls)."""


def cosine_grid(n: int) -> np.ndarray:
    """``n + 1`` node positions in [0, 1], dense at both ends (where a phase meets its
    neighbours, the final coast and the switches of bang-bang controls)."""
    return 0.5 * (1.0 - np.cos(np.pi * np.arange(n + 1) / n))


def refine_grid(tau: np.ndarray) -> np.ndarray:
    """Every interval halved: the new grid contains the old one (nested controls)."""
    out = np.empty(2 * len(tau) - 1)
    out[0::2], out[1::2] = tau, 0.5 * (tau[:-1] + tau[1:])
    return out


@dataclass(frozen=True)
class _Guess:
    """Phase durations and the acceleration at the nodes of each phase (m/s2)."""

    durations_s: np.ndarray
    controls: tuple[np.ndarray, ...]


@dataclass(frozen=True)
class _Scales:
    time_s: float
    distance_m: float
    speed_ms: float
    energy_j: float
    accel_m_s2: float


def _pieces(guess: _Guess, grid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(interval durations, start and end accelerations), all phases in order."""
    h = np.concatenate([d * np.diff(tau) for d, tau in zip(guess.durations_s, grid)])
    return h, np.concatenate([c[:-1] for c in guess.controls]), np.concatenate([c[1:] for c in guess.controls])


def _rollout(vehicle: EVPCMVehicle, e0_j: float, guess: _Guess, grid) -> np.ndarray:
    """Node states (x, v, e) of a guess, shape (3, n + 1), by the exact step."""
    h, a0, a1 = _pieces(guess, grid)
    X = np.zeros((3, len(h) + 1))
    X[:, 0] = (0.0, 0.0, e0_j)
    for i in range(len(h)):
        x, v, used = interval_step(X[0, i], X[1, i], a0[i], a1[i], h[i], vehicle)
        X[:, i + 1] = (x, v, X[2, i] - used)
    return X


def _interval_function(vehicle: EVPCMVehicle, sc: _Scales) -> ca.Function:
    """One interval in scaled units: (x0, v0, e0, a0, a1, h [s]) -> (x1, v1, e1, middle
    Bernstein coefficient of v, the eight inner Bernstein coefficients of e)."""
    x0, v0, e0, a0, a1, h = (ca.SX.sym(n) for n in ("x0", "v0", "e0", "a0", "a1", "h"))
    x1, v1, used, bern = interval_step(sc.distance_m * x0, sc.speed_ms * v0, sc.accel_m_s2 * a0,
                                       sc.accel_m_s2 * a1, h, vehicle, energy_bernstein=True)
    v_mid = v0 + sc.accel_m_s2 * a0 * h / 2.0 / sc.speed_ms
    e_in = ca.vertcat(*[e0 + b / sc.energy_j for b in bern[1:-1]])
    return ca.Function("evpcm_interval", [x0, v0, e0, a0, a1, h],
                       [x1 / sc.distance_m, v1 / sc.speed_ms, e0 - used / sc.energy_j, v_mid, e_in])


class _ShootingNLP:
    """The NLP of one problem on one grid (built in the constructor): an MX graph over
    one SX function per interval, mapped over all intervals, so that CasADi derives it
    once (building takes milliseconds)."""

    def __init__(self, vehicle: EVPCMVehicle, problem: str, e0_j: float, grid: tuple[np.ndarray, ...],
                 scales: _Scales, *, distance_m: float | None = None, vmax_ms: float | None = None,
                 fractions: np.ndarray | None = None):
        self.vehicle, self.problem, self.e0_j, self.grid = vehicle, problem, e0_j, tuple(grid)
        self.scales, self.distance_m, self.vmax_ms = scales, distance_m, vmax_ms
        self.fractions = None if fractions is None else np.asarray(fractions, dtype=float)
        sc = scales
        self.n_int = n_int = sum(len(tau) - 1 for tau in grid)
        fixed = self.fractions is not None
        dur_vars = ca.MX.sym("T" if fixed else "d", 1 if fixed else len(grid))
        durations = (ca.DM(self.fractions) * dur_vars[0] if self.fractions is not None else dur_vars) * sc.time_s
        X = ca.MX.sym("X", 3, n_int + 1)  # (x / X_ref, v / V_ref, e / E_ref) at the nodes
        U = [ca.MX.sym(f"u{p}", len(tau)) for p, tau in enumerate(grid)]  # a / A_ref at each phase's nodes
        step = _interval_function(vehicle, sc)
        h = ca.vertcat(*[durations[p] * ca.DM(np.diff(tau)) for p, tau in enumerate(grid)])
        a0 = ca.vertcat(*[u[:-1] for u in U])
        a1 = ca.vertcat(*[u[1:] for u in U])
        x1, v1, e1, v_mid, e_in = step.map(n_int)(X[0, :-1], X[1, :-1], X[2, :-1], a0.T, a1.T, h.T)
        vmax_s = np.inf if vmax_ms is None else vmax_ms / sc.speed_ms
        n_e = e_in.shape[0]
        # Per interval: eq. 4-6 over it (x, v, e continuity), v within [0, v_max] on its middle
        # Bernstein coefficient and e >= 0 on the inner ones (eq. 9, 30).
        g = ca.vertcat(X[0, 1:] - x1, X[1, 1:] - v1, X[2, 1:] - e1, v_mid, e_in)
        self.g = ca.vec(g)
        lo = np.zeros(4 + n_e)
        hi = np.concatenate([np.zeros(3), [vmax_s], np.full(n_e, np.inf)])
        self.lbg, self.ubg = np.tile(lo, n_int), np.tile(hi, n_int)
        self.w = ca.vertcat(dur_vars, ca.vec(X), *U)
        self.objective = -X[0, -1] if problem == "range" else ca.sum1(dur_vars)
        self._n_dur = dur_vars.numel()
        self._X_slice = slice(self._n_dur, self._n_dur + X.numel())
        self._U_slices, offset = [], self._X_slice.stop
        for u in U:
            self._U_slices.append(slice(offset, offset + u.numel()))
            offset += u.numel()

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        veh, sc, n = self.vehicle, self.scales, self.n_int
        lb, ub = np.full(self.w.numel(), -np.inf), np.full(self.w.numel(), np.inf)
        lb[: self._n_dur] = 1e-3 if self.fractions is not None else 0.0
        Xl, Xu = np.zeros((3, n + 1)), np.full((3, n + 1), np.inf)  # x >= 0, v >= 0, e >= 0 (eq. 9, 30)
        if self.vmax_ms is not None:
            Xu[1, :] = self.vmax_ms / sc.speed_ms
        Xl[:, 0] = Xu[:, 0] = (0.0, 0.0, self.e0_j / sc.energy_j)  # eq. 7, 28
        if self.problem == "range":
            Xl[1:, -1] = Xu[1:, -1] = 0.0  # v(T) = 0, e(T) = 0 (eq. 8)
        else:
            assert self.distance_m is not None  # (the minimum-time problem has its distance)
            Xl[0, -1] = Xu[0, -1] = self.distance_m / sc.distance_m  # x(T) = S (eq. 29)
        lb[self._X_slice], ub[self._X_slice] = Xl.ravel(order="F"), Xu.ravel(order="F")
        for s in self._U_slices:  # eq. 10, 31
            lb[s], ub[s] = veh.a_min / sc.accel_m_s2, veh.a_max / sc.accel_m_s2
        return lb, ub

    def pack(self, guess: _Guess) -> np.ndarray:
        """The NLP vector of a guess: its states come from the exact step, so it is a
        trajectory of eq. 4-6 (it may miss the terminal conditions)."""
        sc = self.scales
        if self.fractions is not None:
            total = float(guess.durations_s.sum())
            guess = _Guess(self.fractions * total, guess.controls)
            dur = np.array([total / sc.time_s])
        else:
            dur = guess.durations_s / sc.time_s
        X = _rollout(self.vehicle, self.e0_j, guess, self.grid)
        X /= np.array([[sc.distance_m], [sc.speed_ms], [sc.energy_j]])
        return np.concatenate([dur, X.ravel(order="F")] + [c / sc.accel_m_s2 for c in guess.controls])

    def unpack(self, w: np.ndarray) -> tuple[_Guess, np.ndarray]:
        """(durations and controls, node states (3, n + 1) in SI units)."""
        sc = self.scales
        if self.fractions is not None:
            durations = self.fractions * w[0] * sc.time_s
        else:
            durations = np.maximum(w[: self._n_dur], 0.0) * sc.time_s
        X = w[self._X_slice].reshape((3, self.n_int + 1), order="F") * np.array(
            [[sc.distance_m], [sc.speed_ms], [sc.energy_j]])
        controls = tuple(w[s] * sc.accel_m_s2 for s in self._U_slices)
        return _Guess(durations, controls), X

    def control(self, guess: _Guess) -> PiecewiseLinearControl:
        return PiecewiseLinearControl.concatenate(*_pieces(guess, self.grid))


def _refined(guess: _Guess) -> _Guess:
    """The same control on the refined grid (exactly representable: linear in between)."""
    return _Guess(guess.durations_s.copy(), tuple(refine_grid(c) for c in guess.controls))


def _scales(guess: _Guess, grid, vehicle: EVPCMVehicle, e0_j: float) -> _Scales:
    X = _rollout(vehicle, e0_j, guess, grid)
    a_ref = max(float(max(np.max(np.abs(c)) for c in guess.controls)), 1e-6)
    return _Scales(time_s=float(guess.durations_s.sum()), distance_m=max(float(X[0, -1]), 1e-6),
                   speed_ms=max(float(X[1].max()), 1e-6), energy_j=e0_j, accel_m_s2=a_ref)


def _sample_phases(control: PiecewiseLinearControl, boundaries_s, grid) -> _Guess:
    """Controls of a guess on phases [b0, b1], [b1, b2], [b2, b3]: ``control`` at the
    nodes, each phase's end nodes taken just inside the phase."""
    b = np.asarray(boundaries_s, dtype=float)
    controls = []
    eps = 1e-9 * max(b[-1], 1.0)
    for p, tau in enumerate(grid):
        t = b[p] + (b[p + 1] - b[p]) * tau
        t[0], t[-1] = min(t[0] + eps, t[-1]), max(t[-1] - eps, t[0])
        controls.append(np.asarray(control(t), dtype=float))
    return _Guess(np.diff(b), tuple(controls))


def _solve(nlp: _ShootingNLP, guess: _Guess, what: str, warm=None):
    lbx, ubx = nlp.bounds()
    kw = {} if warm is None else dict(lam_x0=warm[0], lam_g0=warm[1])
    res = solve_nlp(f"evpcm_{nlp.problem}_ocp", nlp.w, nlp.objective, nlp.g, x0=np.clip(nlp.pack(guess), lbx, ubx),
                    lbx=lbx, ubx=ubx, lbg=nlp.lbg, ubg=nlp.ubg, what=what, **kw)
    sol, X = nlp.unpack(res.x)
    return res, sol, X


def _objective(problem: str, sol: _Guess, X: np.ndarray) -> float:
    return float(X[0, -1]) if problem == "range" else float(sol.durations_s.sum())


def _solve_with_refinement(vehicle, problem, e0_j, intervals, guess: _Guess, what: str, *,
                           free_durations: bool, **kw):
    """Solve on the grid of ``intervals``, then on the refined grid, warm-started.

    1. coarse grid, phase durations fixed as fractions of the free T (the guess's);
    2. (travel time) the same grid with free phase durations, warm-started from 1 with
       its multipliers, so that switches of the control move onto phase boundaries;
    3. refined grid (every interval halved), the phase fractions of the better of 1 and
       2 fixed, started from it: the coarse optimum is a point of this NLP, so the
       change of the objective measures the discretisation error.
    """
    grid = tuple(cosine_grid(n) for n in intervals)
    scales = _scales(guess, grid, vehicle, e0_j)
    sign = -1.0 if problem == "range" else 1.0  # minimised: sign * objective
    fixed = _ShootingNLP(vehicle, problem, e0_j, grid, scales, fractions=guess.durations_s / guess.durations_s.sum(),
                         **kw)
    res_c, sol_c, X_c = _solve(fixed, guess, what)
    stages = [("fixed phases", res_c.iterations)]
    if free_durations:
        free = _ShootingNLP(vehicle, problem, e0_j, grid, scales, **kw)
        lam_x = np.concatenate([np.zeros(len(grid)), res_c.lam_x[1:]])
        try:
            res_b, sol_b, X_b = _solve(free, sol_c, what + " (free phase durations)", warm=(lam_x, res_c.lam_g))
        except StrategistError:
            res_b = None
        if res_b is not None and sign * _objective(problem, sol_b, X_b) < sign * _objective(problem, sol_c, X_c):
            res_c, sol_c, X_c = res_b, sol_b, X_b
        stages.append(("free phases", None if res_b is None else res_b.iterations))
    fine_grid = tuple(refine_grid(tau) for tau in grid)
    fine = _ShootingNLP(vehicle, problem, e0_j, fine_grid, scales,
                        fractions=sol_c.durations_s / sol_c.durations_s.sum(), **kw)
    res_f, sol_f, X_f = _solve(fine, _refined(sol_c), what + " (refined grid)")
    stages.append(("refined grid", res_f.iterations))
    J_c, J_f = _objective(problem, sol_c, X_c), _objective(problem, sol_f, X_f)
    refinement = {"intervals": list(intervals), "objective": J_c, "refined_intervals": [2 * n for n in intervals],
                  "refined_objective": J_f, "relative_change": (J_f - J_c) / J_c,
                  "iterations": dict(stages)}
    return fine, res_f, sol_f, X_f, refinement


def _describe(nlp: _ShootingNLP, sol: _Guess, X: np.ndarray):
    """The control, the peak speed and the cruise speed: the speed where |a| is least on
    the longest stretch of nodes with |a| within 1 % of its maximum, if that stretch
    lasts a fifth of T or more (None otherwise)."""
    control = nlp.control(sol)
    # Speeds inside the intervals (v is quadratic: nine samples bracket its maximum).
    s = np.linspace(0.0, 1.0, 9)[None, :]
    h = np.diff(control.breaks_s)[:, None]
    a0, a1 = control.a_start[:, None], control.a_end[:, None]
    peak = float(max((X[1, :-1, None] + h * s * (a0 + (a1 - a0) * s / 2.0)).max(), X[1].max()))
    t_nodes = control.breaks_s
    a_nodes = np.concatenate([control.a_start, control.a_end[-1:]])
    idx = np.flatnonzero(np.abs(a_nodes) <= 0.01 * max(np.abs(a_nodes).max(), 1e-12))
    cruise = None
    if idx.size:
        runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
        run = max(runs, key=lambda r: t_nodes[r[-1]] - t_nodes[r[0]])
        if t_nodes[run[-1]] - t_nodes[run[0]] >= 0.2 * control.final_time_s:
            cruise = float(X[1, run[np.argmin(np.abs(a_nodes[run]))]])
    return control, peak, cruise


def _result(nlp: _ShootingNLP, res, sol: _Guess, X: np.ndarray, refinement: dict, t_start: float, guess_name: str,
            **extra) -> EVPCMSolution:
    control, peak, cruise = _describe(nlp, sol, X)
    distance = float(X[0, -1]) if nlp.problem == "range" else nlp.distance_m
    assert distance is not None  # (the minimum-time problem has its distance)
    return EVPCMSolution(
        problem=nlp.problem, method="ocp", status="optimal", e0_j=nlp.e0_j,
        distance_m=distance, vmax_ms=nlp.vmax_ms,
        final_time_s=control.final_time_s, final_energy_j=float(X[2, -1]), final_speed_ms=float(X[1, -1]),
        peak_speed_ms=peak, cruise_speed_ms=cruise, solve_time_s=time.perf_counter() - t_start, control=control,
        refinement=refinement,
        details={"equations": "(3)-(10)" if nlp.problem == "range" else "(24)-(31)",
                 "transcription": "multiple shooting, 3 phases, piecewise-linear a, exact interval steps",
                 "phase_durations_s": [float(d) for d in sol.durations_s], "guess": guess_name,
                 "iterations": res.iterations, "return_status": res.return_status,
                 "final_distance_m": float(X[0, -1]), **extra})


# ------------------------------------------------------------------------------ range
def solve_range_ocp(vehicle: EVPCMVehicle, e0_j: float | None = None, *,
                    intervals: tuple[int, int, int] = DEFAULT_INTERVALS) -> EVPCMSolution:
    """Maximise x(T) (eq. 3) subject to eq. 4-10 with free T, from the parametric guess."""
    e0 = vehicle.battery.initial_energy_j if e0_j is None else float(e0_j)
    t_start = time.perf_counter()
    par = solve_range_parametric(vehicle, e0)
    A, t1, t2 = par.details["A_m_s2"], par.details["t1_s"], par.details["t2_s"]
    durations = np.array([t1, t2 - t1, t1])
    tau = [cosine_grid(n) for n in intervals]
    guess = _Guess(durations, (A * (1.0 - tau[0]), np.zeros(len(tau[1])), -A * tau[2]))
    # A cruise too short to carry its intervals (small E0): give it a fair share of T.
    if durations[1] < MIN_PHASE_FRACTION * durations.sum():
        durations = np.array([0.4, 0.2, 0.4]) * durations.sum()
        guess = _sample_phases(par.control, np.concatenate([[0.0], np.cumsum(durations)]),
                               [cosine_grid(n) for n in intervals])
    nlp, res, sol, X, refinement = _solve_with_refinement(vehicle, "range", e0, intervals, guess,
                                                          "range problem (3)-(10)", free_durations=False)
    return _result(nlp, res, sol, X, refinement, t_start, "parametric (19)-(23)", parametric_range_m=par.distance_m)


# ------------------------------------------------------------------------------- time
def _truncate(control: PiecewiseLinearControl, vehicle: EVPCMVehicle, distance_m: float) -> PiecewiseLinearControl:
    """``control`` cut where it has covered ``distance_m`` (exact steps; x is monotone)."""
    from scipy.optimize import brentq

    x, v = 0.0, 0.0
    for i, (t0, t1, a0, a1) in enumerate(zip(control.breaks_s[:-1], control.breaks_s[1:], control.a_start,
                                             control.a_end)):
        h = t1 - t0
        x_end, v_end, _ = interval_step(x, v, a0, a1, h, vehicle)
        if x_end >= distance_m:
            def short(tau, x=x, v=v, a0=a0, a1=a1, h=h):
                return interval_step(x, v, a0, a0 + (a1 - a0) * tau / h, tau, vehicle)[0] - distance_m

            tau = brentq(short, 0.0, h, xtol=1e-12 * max(h, 1.0)) if h > 0 else 0.0
            a_cut = a0 + (a1 - a0) * tau / h if h > 0 else a0
            breaks = np.concatenate([control.breaks_s[: i + 1], [t0 + tau]])
            return PiecewiseLinearControl(breaks, np.concatenate([control.a_start[:i], [a0]]),
                                          np.concatenate([control.a_end[:i], [a_cut]]))
        x, v = x_end, v_end
    raise ValueError("the control never covers the distance")


def _time_guess(vehicle, distance_m, e0_j, vmax_ms):
    """(control over [0, T], its phase boundaries, name): the closed form where it
    applies, else parametric (45), else (where (45) cannot cover S on E0) the range
    solution cut at S."""
    chk = closed_form_check(vehicle, distance_m, e0_j, vmax_ms)
    if chk.applies:
        return chk.control, [chk.switch_time_s, chk.final_time_s], f"closed form ({chk.policy})"
    if time_parametric_feasible(vehicle, distance_m, e0_j, vmax_ms)[0]:
        par = solve_time_parametric(vehicle, distance_m, e0_j, vmax_ms)
        return par.control, [par.details["t1_s"], par.details["t2_s"]], "parametric (45)-(49)"
    rng = solve_range_parametric(vehicle, e0_j)
    name = "parametric range (19) cut at S"
    if rng.distance_m <= distance_m:
        rng = solve_range_ocp(vehicle, e0_j)
        name = "range optimum cut at S"
        if rng.distance_m <= distance_m * (1.0 + 1e-9):
            raise InfeasibleError(
                f"S = {distance_m:g} m is beyond the range on E0 = {e0_j:g} J: at most "
                f"x*(T) = {rng.distance_m:.6g} m (range problem (3)-(10))")
    cut = _truncate(rng.control, vehicle, distance_m)
    phases = rng.details.get("phase_durations_s") or [rng.details["t1_s"], rng.details["t2_s"] - rng.details["t1_s"]]
    return cut, list(np.minimum(np.cumsum(phases)[:2], cut.final_time_s)), name


def solve_time_ocp(vehicle: EVPCMVehicle, distance_m: float, e0_j: float, vmax_ms: float | None = None, *,
                   intervals: tuple[int, int, int] = DEFAULT_INTERVALS) -> EVPCMSolution:
    """Minimise T (eq. 24) subject to eq. 25-31 (v_max None: no speed limit)."""
    t_start = time.perf_counter()
    control, (b1, b2), name = _time_guess(vehicle, distance_m, e0_j, vmax_ms)
    T = control.final_time_s
    d = MIN_PHASE_FRACTION * T
    b1 = min(max(b1, d), T - 2 * d)
    b2 = min(max(b2, b1 + d), T - d)
    guess = _sample_phases(control, [0.0, b1, b2, T], [cosine_grid(n) for n in intervals])
    nlp, res, sol, X, refinement = _solve_with_refinement(vehicle, "time", e0_j, intervals, guess,
                                                          "travel-time problem (24)-(31)", free_durations=True,
                                                          distance_m=distance_m,
                                                          vmax_ms=vmax_ms)
    return _result(nlp, res, sol, X, refinement, t_start, name)
