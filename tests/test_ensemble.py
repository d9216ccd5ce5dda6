"""Ensemble forecasts in, and a plan's risk from their members.

Readers (Open-Meteo Ensemble JSON, tables of members; GHI alone split by pvlib's
decomposition), the members' sun against each member's own weather, the vectorised
drive of a plan under every member against full forward simulations, the risk of a
hand-made ensemble whose answer the full simulations give, and the risk said in words
with no impossible SoC."""

from __future__ import annotations

import copy
import re
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pvlib
import pytest

import strategist as ss
from ensemble_fixtures import daily_factors, openmeteo_ensemble
from forecast_fixtures import (SyntheticWeather, openmeteo_location, openmeteo_multi, realistic_truth, route_sites,
                               solcast_multisite, solcast_records)
from strategist.config import PlannerSettings
from strategist.controller.ensemble_risk import MemberSpread, explain_risk, member_risk
from strategist.model.problem import prepare
from strategist.plan import Plan, RiskSummary, SolverStats
from strategist.controller.risk import Z10, PlanRisk
from strategist.errors import InputError
from strategist.model.forecast import read_forecast
from strategist.model.solar import solar_position
from strategist.model.vehicle import usable_energy_j
from strategist.nlp.ocp import InitialState
from strategist.simulator.ensemble import simulate_members
from strategist.simulator.forward import simulate_profile

FIRST_DAY, DAYS = "2025-08-23", 9


@pytest.fixture(scope="module")
def route():
    return ss.load_route()


@pytest.fixture(scope="module")
def sites(route):
    return route_sites(route, 1000.0)


@pytest.fixture(scope="module")
def base(sites):
    """The clear sky as Open-Meteo reports it at the sites, the race week (made once)."""
    return openmeteo_multi(SyntheticWeather(), sites, FIRST_DAY, DAYS)


def _ensemble(base, sites, factors, **kw):
    return read_forecast(openmeteo_ensemble(None, sites, FIRST_DAY, DAYS, factors, base=base, **kw))


# ----------------------------------------------------------------------------- readers
def test_openmeteo_ensemble_members_mean_and_quantiles(base, sites):
    f = daily_factors(7, DAYS, seed=1, bias=0.9)
    w = _ensemble(base, sites, f)
    assert w.n_members == 7 and w.member_names[0] == "member 00 (control)" and w.member_names[3] == "member 03"
    site = w.data.sites[1]
    ghi = np.stack([m.sites[1].ghi for m in w.data.members])
    np.testing.assert_allclose(site.ghi, ghi.mean(axis=0))
    np.testing.assert_allclose(site.ghi10, np.percentile(ghi, 10, axis=0))
    # Each member is the base times its day's factor (to the file's 0.1 W/m2).
    clear = np.asarray(base[1]["hourly"]["shortwave_radiation"], float)
    noon = int(np.argmax(clear[24:48])) + 24  # local noon of day 1 (the 24th)
    for m in (0, 4):
        assert w.data.members[m].sites[1].ghi[noon] == pytest.approx(clear[noon] * f[m, 1], abs=0.06)
    assert site.dni is None and site.dhi is None  # shortwave alone: split by the weather
    assert w.with_scenario("p10").scenario == "p10"


def test_several_models_make_one_ensemble(base, sites):
    icon = openmeteo_ensemble(None, sites, FIRST_DAY, DAYS, daily_factors(4, DAYS, seed=2), model="icon_seamless",
                              base=base)
    gfs = openmeteo_ensemble(None, sites, FIRST_DAY, DAYS, daily_factors(3, DAYS, seed=3), model="gfs025", base=base)
    for a, b in zip(icon, gfs):
        a["hourly"].update({k: v for k, v in b["hourly"].items() if k != "time"})
        a["hourly_units"].update(b["hourly_units"])
    w = read_forecast(icon)
    assert w.n_members == 7
    assert "gfs025 member 02" in w.member_names and "icon_seamless member 00 (control)" in w.member_names


def test_a_bad_member_is_named_with_its_own_key(base, sites):
    obj = openmeteo_ensemble(None, sites, FIRST_DAY, DAYS, daily_factors(5, DAYS, seed=4), base=base)
    bad = copy.deepcopy(obj)
    bad[1]["hourly"]["shortwave_radiation_member03"][30] = None
    with pytest.raises(InputError, match="member 03.*NaN or missing") as e:
        read_forecast(bad)
    assert e.value.field == "hourly.shortwave_radiation_member03"
    bad = copy.deepcopy(obj)
    del bad[2]["hourly"]["shortwave_radiation_member04"]
    with pytest.raises(InputError, match="other members than location 0"):
        read_forecast(bad)
    bad = copy.deepcopy(obj)
    bad[0]["hourly"]["shortwave_radiation_member02"] = bad[0]["hourly"]["shortwave_radiation_member02"][:-3]
    with pytest.raises(InputError) as e:
        read_forecast(bad)
    assert e.value.field == "hourly.shortwave_radiation_member02"


def _member_rows(records, member, lat, lon):
    return [{"member": member, "latitude": lat, "longitude": lon, **{k: v for k, v in r.items()
                                                                     if k in ("period_end", "period", "ghi")}}
            for r in records]


def test_a_table_of_members_csv_and_json(tmp_path):
    truth = realistic_truth()
    start, end = pd.Timestamp("2025-08-24T00:00Z"), pd.Timestamp("2025-08-25T00:00Z")
    places = [(-12.4634, 130.8456), (-14.465, 132.2635)]
    recs = {p: solcast_records(truth, *p, start, end, percentiles=False) for p in places}
    rows, members = [], []
    for m, f in enumerate((0.8, 1.0, 1.1)):
        sites_json = []
        for p in places:
            scaled = [{**r, "ghi": round(r["ghi"] * f)} for r in recs[p]]
            rows += _member_rows(scaled, f"m{m}", *p)
            sites_json.append({"latitude": p[0], "longitude": p[1],
                               "forecasts": [{k: r[k] for k in ("period_end", "period", "ghi")} for r in scaled]})
        members.append({"member": f"m{m}", "sites": sites_json})
    csv = tmp_path / "members.csv"
    pd.DataFrame(rows).to_csv(csv, index=False)
    from_csv, from_json = read_forecast(str(csv)), read_forecast({"members": members})
    assert from_csv.member_names == ("m0", "m1", "m2") == from_json.member_names
    for a, b in zip(from_csv.data.sites, from_json.data.sites):
        np.testing.assert_allclose(a.ghi, b.ghi)
    # A bad value is named by member, file row and field.
    frame = pd.DataFrame(rows)
    i = int(np.flatnonzero((frame["member"] == "m1").to_numpy())[5])
    frame.loc[i, "ghi"] = -5
    frame.to_csv(csv, index=False)
    with pytest.raises(InputError, match=rf"member 'm1'.*row {i + 2}.*below 0") as e:
        read_forecast(str(csv))
    assert e.value.field == "ghi"
    # Members must share their periods.
    short = copy.deepcopy(members)
    short[2]["sites"][1]["forecasts"] = short[2]["sites"][1]["forecasts"][:-1]
    with pytest.raises(InputError, match="'m2'.*periods differ") as e:
        read_forecast({"members": short})
    assert e.value.field == "period_end"
    with pytest.raises(InputError, match="at least 2 members"):
        read_forecast({"members": members[:1]})


@pytest.mark.parametrize("model", ["erbs", "dirint"])
def test_ghi_alone_is_split_as_pvlib_splits_it(model):
    """A shortwave-only forecast is read (no longer refused), and its hourly DNI is what
    pvlib's model gives the truth's GHI minute by minute (within 4 % over the day)."""
    truth, lat, lon = realistic_truth(), -19.65, 134.19
    loc = openmeteo_location(truth, lat, lon, "2025-08-25", 1)
    for k in ("direct_normal_irradiance", "diffuse_radiation"):
        del loc["hourly"][k], loc["hourly_units"][k]
    w = read_forecast(loc, decomposition=model)
    lat, lon = loc["latitude"], loc["longitude"]
    times = pd.date_range("2025-08-24T21:00Z", "2025-08-25T10:00Z", freq="1min")
    pos = pvlib.solarposition.get_solarposition(times, lat, lon)
    ghi = truth.irradiance(np.full(len(times), lat), np.full(len(times), lon), times, pos)["ghi"]
    g = pd.Series(ghi, index=times)
    if model == "erbs":
        expected = pvlib.irradiance.erbs(g, pos["zenith"], times)["dni"]
    else:
        expected = pvlib.irradiance.dirint(g, pos["zenith"], times)
    got = w.irradiance(np.full(len(times), lat), np.full(len(times), lon), times, solar_position(
        np.full(len(times), lat), np.full(len(times), lon), times))["dni"]
    day = pos["apparent_elevation"].to_numpy() > 10.0
    ratio = np.sum(got[day]) / np.nansum(np.asarray(expected)[day])
    assert ratio == pytest.approx(1.0, abs=0.04)


# ----------------------------------------------------------------------------- the members' sun and drive
@pytest.fixture(scope="module")
def ensemble(base, sites):
    """Biased and unbiased members: three means of the sun (0.75, 0.95, 1.1) with their own
    day-to-day spread."""
    f = np.concatenate([daily_factors(3, DAYS, seed=5, bias=b, spread=0.1) for b in (0.75, 0.95, 1.1)])
    return _ensemble(base, sites, f)


def test_members_sun_is_each_members_own(ensemble, route):
    lat, lon = route.position_at(np.linspace(0.0, route.length_m, 700))
    times = pd.date_range("2025-08-23T20:00Z", periods=700, freq="17min")
    pos = solar_position(lat, lon, times)
    irr = ensemble.member_irradiance(lat, lon, times, pos)
    for i in (0, 4, 8):
        own = ensemble.member(i).irradiance(lat, lon, times, pos)
        for k in ("ghi", "dni", "dhi"):
            np.testing.assert_allclose(irr[k][i], own[k], rtol=1e-12, atol=1e-9)


def _problem(route, weather, vehicle=None):
    return prepare(ss.load_event(), vehicle or ss.load_vehicle(), route, weather, PlannerSettings(step_km=10))


@pytest.mark.parametrize("vehicle,kmh", [(None, 55.0), (None, 75.0), ("challenger-4m2", 70.0)])
def test_fast_members_agree_with_full_forward_simulations(ensemble, route, vehicle, kmh):
    """The members driven together against :func:`simulate_profile` under each member's own
    weather: the SoC at every fine point within 1e-9, curtailment within 1 J (55 km/h
    fills the pack; the challenger car's battery table takes the second pass)."""
    veh = ss.load_vehicle(f"configs/vehicles/{vehicle}.toml") if vehicle else None
    p = _problem(route, ensemble, veh)
    v = np.minimum(p.grid.node_limit_ms, kmh / 3.6)
    fwd = simulate_profile(p.route, p.grid, p.calendar, ensemble, p.vehicle, v, start_soc=p.start_soc)
    runs = simulate_members(p.route, p.grid, p.calendar, ensemble, p.vehicle, fwd, start_soc=p.start_soc)
    for i in (0, 8):
        full = simulate_profile(p.route, p.grid, p.calendar, ensemble.member(i), p.vehicle, v, start_soc=p.start_soc)
        np.testing.assert_allclose(runs.soc[i], full.soc, atol=1e-9)
        assert runs.curtailed_j[i] == pytest.approx(full.curtailed_j, abs=1.0)
        evenings = [c.soc_evening for c in full.camps]
        assert runs.min_soc[i] == pytest.approx(min(full.min_soc, *evenings), abs=1e-9)
    if kmh == 55.0 and vehicle is None:
        assert runs.curtailed_j.max() > 1e6  # the test did exercise a full pack


# ----------------------------------------------------------------------------- risk from members
def _first_below_km(full, floor):
    """Where a full forward run first goes below the floor (recorded points, camps' evenings), km."""
    i = np.flatnonzero(full.soc < floor - 1e-9)
    km = [full.distance_m[i[0]] / 1000.0] if len(i) else []
    km += [c.distance_m / 1000.0 for c in full.camps if c.soc_evening < floor - 1e-9]
    return min(km) if km else None


@pytest.fixture(scope="module")
def known(base, sites, route):
    """A hand-made ensemble: each member a constant factor on the clear sky (0.7 to 1.1),
    a plan at the speed the mean just holds; the truth for each member from a full
    forward simulation under it."""
    factors = np.repeat(np.linspace(0.7, 1.1, 7)[:, None], DAYS, axis=1)
    w = _ensemble(base, sites, factors)
    p = _problem(route, w)
    v = np.minimum(p.grid.node_limit_ms, 66.0 / 3.6)
    step = 250.0  # coarser than the check's 100 m: the same physics, faster
    fwd = simulate_profile(p.route, p.grid, p.calendar, w, p.vehicle, v, start_soc=p.start_soc, step_m=step)
    risk = member_risk(p, fwd, InitialState(soc=p.start_soc), w)
    full = [simulate_profile(p.route, p.grid, p.calendar, w.member(i), p.vehicle, v, start_soc=p.start_soc,
                             step_m=step) for i in range(w.n_members)]
    return SimpleNamespace(problem=p, weather=w, fwd=fwd, risk=risk, full=full)


def test_member_risk_is_what_each_member_does(known):
    floor = known.problem.vehicle.battery.soc_min
    truth_km = [_first_below_km(f, floor) for f in known.full]
    failing = [i for i, km in enumerate(truth_km) if km is not None]
    assert 0 < len(failing) < known.weather.n_members  # the plan holds in some members only
    assert list(known.risk.failing) == failing == list(range(len(failing)))  # the darkest members fail
    assert known.risk.probability_below_floor == pytest.approx(len(failing) / known.weather.n_members)
    for i in failing:
        assert known.risk.breach_km[i] == pytest.approx(truth_km[i], abs=0.3)
        day = known.problem.calendar.day_index(np.interp(truth_km[i] * 1000.0, known.full[i].distance_m,
                                                          known.full[i].clock_s), arrival=True) + 1
        assert known.risk.breach_day[i] == day
        short = (floor - min(known.full[i].min_soc, *[c.soc_evening for c in known.full[i].camps]))
        assert known.risk.shortfall_kwh[i] == pytest.approx(short * known.risk.pack_j / 3.6e6, rel=1e-6)
    arrival = np.array([f.soc[-1] for f in known.full])
    np.testing.assert_allclose(known.risk.runs.final_soc, arrival, atol=1e-9)


def test_the_members_shortfall_holds_the_share(known):
    """The sun's part of the back-off from members: with the floor raised by it from the
    start, at least ``share`` of the members keep their lowest SoC of every segment above
    the plan's SoC less the raise (from their own mean, which the plan is made on)."""
    runs = known.risk.runs
    spread = MemberSpread.of(known.risk, 0)
    k = np.arange(runs.node_soc.shape[1])
    mean_low = np.concatenate([[0.0], runs.segment_min_soc.mean(axis=0)])
    mean_node = runs.node_soc.mean(axis=0)
    low = np.concatenate([runs.node_soc[:, :1], runs.segment_min_soc], axis=1)
    for share in (1.0, 6 / 7, 0.5):
        b = spread.shortfall(np.zeros_like(k), k, share)
        assert b[0] == 0.0 and np.all(b >= 0.0)
        held = (low - mean_low - (runs.node_soc[:, :1] - mean_node[0]))[:, 1:] >= -b[1:] - 1e-12
        assert np.all(held.mean(axis=0) >= share - 1e-9)
        # ... and no more than it needs: one member fewer would not hold that share somewhere.
        if share < 1.0:
            assert np.any(held.mean(axis=0) < share + 1.0 / len(held) - 1e-9)
    assert np.all(spread.shortfall(k * 0, k, 1.0) >= spread.shortfall(k * 0, k, 0.5))
    dim = MemberSpread.of(known.risk, 0, sun_gain=0.8)  # a sun learned 20 % darker: its spread too
    np.testing.assert_allclose(dim.shortfall(k * 0, k, 6 / 7), 0.8 * spread.shortfall(k * 0, k, 6 / 7))


def test_a_slower_day_that_holds_the_members(known):
    """For the members a plan fails in: the least slowing on one day up to the first that
    fails which holds the floor in every member, checked here by a full forward run under
    each member of the slower speeds (not the members' fast drive)."""
    from strategist.controller.ensemble_risk import holding_change

    p, w = known.problem, known.weather
    rollout = SimpleNamespace(speed_ms=np.minimum(p.grid.node_limit_ms, 66.0 / 3.6), clock_s=known.fwd.node_clock_s)
    change = holding_change(p, rollout, InitialState(soc=p.start_soc), w, known.risk)
    assert change is not None and change.members == w.n_members
    assert change.day <= int(np.min(known.risk.breach_day[known.risk.failing]))
    v = np.asarray(rollout.speed_ms, dtype=float).copy()
    day = p.calendar.day_index(np.asarray(rollout.clock_s), arrival=True) + 1
    v[day == change.day] = np.maximum(v[day == change.day] - change.slower_kmh / 3.6, 10.0 / 3.6)
    floor = p.vehicle.battery.soc_min
    held = 0
    for i in range(w.n_members):
        f = simulate_profile(p.route, p.grid, p.calendar, w.member(i), p.vehicle, v, start_soc=p.start_soc, step_m=250.0)
        held += min([f.min_soc] + [c.soc_evening for c in f.camps]) >= floor - 1e-9
    assert held == change.holding > w.n_members - len(known.risk.failing)
    assert change.later_min > 0.0


def _soc_numbers(text: str) -> list[float]:
    """The numbers a text states as SoC ("SoC 0.15", "SoC 0.16 to 0.31", "the lowest SoC 0.171")."""
    out = []
    for m in re.finditer(r"SoC ((?:-?\d+\.\d+)(?: to -?\d+\.\d+)?)", text):
        out += [float(x) for x in re.findall(r"-?\d+\.\d+", m.group(1))]
    return out


def test_the_risk_said_in_members_terms(known):
    p, risk = known.problem, known.risk
    summary = RiskSummary(method="forecast P10", p10_min_soc=0.1, p10_margin_soc=-0.05, p10_margin_km=3000.0,
                          probability_below_floor=0.4)
    rollout = SimpleNamespace(soc=known.fwd.node_soc, clock_s=known.fwd.node_clock_s,
                              speed_ms=np.minimum(p.grid.node_limit_ms, 66.0 / 3.6))
    sigma = PlanRisk("forecast P10", 0.1, -0.05, 3000.0, 0.4, sigma_soc=np.zeros(len(rollout.soc)))
    got = explain_risk(summary, p, rollout, InitialState(soc=p.start_soc), known.fwd, sigma, known.weather)
    n, bad = known.weather.n_members, len(risk.failing)
    assert got is not None and summary.members.holding == n - bad
    s = summary.statement
    assert s.startswith(f"the floor holds in {n - bad} of {n} members; the {bad} that fail reach it on ")
    m = summary.members
    assert f"{m.advice_slower_kmh:g} km/h less on day {m.advice_day} holds it in {m.advice_holding} of {n}" in s
    lo, hi = np.nanmin(risk.breach_km), np.nanmax(risk.breach_km)
    assert f"km {lo:.0f} and {hi:.0f}" in s and f"{summary.shortfall_kwh:.1f} kWh short" in s
    assert summary.first_breach_km == pytest.approx(lo)
    assert summary.first_breach_day == int(risk.breach_day[risk.failing].min())
    assert all(0.0 <= x <= 1.0 for x in _soc_numbers(s))
    again = Plan.from_dict(_plan_with(summary).to_dict()).risk
    assert again.members == summary.members and again.statement == s
    # The fan (the dashboard's): the members' SoC at the plan's nodes, ordered, never outside [0, 1].
    m = summary.members
    fan = np.array([m.fan_soc_min, m.fan_soc_p10, m.fan_soc_p50, m.fan_soc_p90, m.fan_soc_max])
    assert fan.shape == (5, len(known.fwd.node_soc)) == (5, len(m.fan_km))
    assert np.all(np.diff(fan, axis=0) >= 0.0) and fan.min() >= 0.0 and fan.max() <= 1.0
    np.testing.assert_allclose(fan[0], np.clip(risk.runs.node_soc.min(axis=0), 0.0, 1.0), atol=1e-4)
    np.testing.assert_allclose(m.fan_km, p.grid.node_m / 1000.0, atol=1e-3)


def _plan_with(risk: RiskSummary) -> Plan:
    from strategist.plan import PlanNodes, PlanSegments, PlanStart

    return Plan(status="optimal", message="", event="e", vehicle="v", route="r", weather="w", timezone="UTC",
                step_km=10.0, start=PlanStart(0.0, 0.95, 0.0), nodes=PlanNodes.empty(), segments=PlanSegments.empty(),
                control_stops=[], camps=[], totals=None, solver=SolverStats(), risk=risk)


def test_the_p10_risk_said_in_the_same_terms(route):
    """Only a P10: where under it the floor is first reached, and the energy short of it,
    never the SoC the error model extrapolates below 0."""
    p = _problem(route, None)
    n = p.grid.n_segments + 1
    soc = np.linspace(0.95, 0.15, n)
    sigma = np.linspace(0.0, 2.0, n)  # far more than the pack: the P10 SoC ends near -2.4
    clock = np.linspace(0.0, p.calendar.total_s * 0.95, n)
    low = soc - Z10 * sigma
    found = PlanRisk("error model", float(low.min()), float(low.min() - 0.15), 3000.0, 0.5, sigma_soc=sigma)
    summary = RiskSummary(method="error model", p10_min_soc=found.p10_min_soc, p10_margin_soc=found.p10_margin_soc,
                          p10_margin_km=3000.0, probability_below_floor=0.5)
    assert summary.p10_min_soc == 0.0 and summary.p10_margin_soc == pytest.approx(-0.15)  # never below an empty pack
    explain_risk(summary, p, SimpleNamespace(soc=soc, clock_s=clock), InitialState(), None, found, None)
    first = int(np.flatnonzero(low < 0.15)[0])
    km = p.grid.node_m[first] / 1000.0
    day = int(p.calendar.day_index(clock[first], arrival=True)) + 1
    short = (0.15 - low.min()) * usable_energy_j(p.vehicle) / 3.6e6
    assert summary.first_breach_km == pytest.approx(km) and summary.first_breach_day == day
    assert summary.shortfall_kwh == pytest.approx(short)
    assert summary.statement.startswith(f"under the P10 sun the floor is reached on day {day} at km {km:.0f}")
    assert "runs down to the floor" in summary.statement  # the nominal ends at the floor: 50 % by construction
    text = _plan_with(summary).summary()
    assert all(0.0 <= x <= 1.0 for x in _soc_numbers(text)) and "-2." not in text


@pytest.mark.slow
def test_a_plan_on_an_ensemble(base, sites, route):
    """The pipeline end to end on a few members: planned on their mean, its risk from them."""
    w = _ensemble(base, sites, daily_factors(5, DAYS, seed=8, bias=0.97, spread=0.08))
    plan = ss.plan_race(ss.load_event(), ss.load_vehicle(), route, w, PlannerSettings(step_km=20), baseline=False)
    assert plan.status == "optimal"
    r = plan.risk
    assert r.members is not None and r.members.members == 5
    assert re.search(r"the floor holds in (all 5|\d of 5) members", r.statement)
    line = next(ln for ln in plan.summary().splitlines() if ln.startswith("risk"))
    assert "ensemble of 5 members" in line and all(0.0 <= x <= 1.0 for x in _soc_numbers(line))
    assert plan.summary_json()["risk"]["members"]["members"] == 5


def test_the_service_takes_ensembles_as_uploads(base, sites):
    """POST /v1/forecast's check (its schema, then the reader): an Open-Meteo Ensemble
    response of shortwave only (split by the decomposition model) and a table of members
    are ensembles of their members; a member table without sites names the place."""
    import datetime as dt
    import json

    from service.errors import BadRecord
    from service.forecast_reader import check_upload

    now = dt.datetime(2025, 8, 20, tzinfo=dt.timezone.utc)
    om = openmeteo_ensemble(None, sites, FIRST_DAY, DAYS, daily_factors(3, DAYS, seed=9), base=base)
    assert "direct_normal_irradiance" not in om[0]["hourly"]
    assert len(check_upload(json.dumps(om).encode(), "f1", now).data.members) == 3
    solcast = solcast_multisite(SyntheticWeather(), sites[:2], pd.Timestamp(FIRST_DAY, tz="UTC"),
                                pd.Timestamp(FIRST_DAY, tz="UTC") + pd.Timedelta(days=3))
    table = {"members": [{"member": "m01", **solcast}, {"member": "m02", **solcast}]}
    assert len(check_upload(json.dumps(table).encode(), "f2", now).data.members) == 2
    with pytest.raises(BadRecord, match="members.0"):
        check_upload(json.dumps({"members": [{"member": "m01"}]}).encode(), "f3", now)


# ----------------------------------------------------------------------------- plans that hold in members
def test_a_plan_that_holds_in_a_share_of_the_members(base, sites, route):
    """``risk_method = "members"``: the floor raised by the members' own spread holds it in
    4 of 5 members (checked by a full forward run under the second darkest), where the
    nominal plan on their mean runs to the floor and fails in the darker ones. Open loop:
    the back-off guards the whole race (``risk_horizon_h`` longer than it)."""
    w = _ensemble(base, sites, np.repeat(np.linspace(0.94, 1.02, 5)[:, None], DAYS, axis=1))
    event, vehicle = ss.load_event(), ss.load_vehicle()
    floor = vehicle.battery.soc_min
    common = dict(step_km=10, risk_horizon_h=240.0)
    nominal = ss.plan_race(event, vehicle, route, w, PlannerSettings(**common), baseline=False)
    held = ss.plan_race(event, vehicle, route, w, PlannerSettings(**common, risk_confidence=0.8,
                                                                  risk_method="members"), baseline=False)
    assert nominal.status == held.status == "optimal"
    assert nominal.risk.members.holding < 4
    assert held.risk.confidence == 0.8 and held.risk.members.holding >= 4
    assert held.totals.driving_time_h > nominal.totals.driving_time_h  # the price of holding it
    p = prepare(event, vehicle, route, w, PlannerSettings(**common))
    v = np.asarray(held.nodes.speed_kmh) / 3.6  # (the plan from the start: one per node)
    dark = simulate_profile(p.route, p.grid, p.calendar, w.member(1), p.vehicle, v, start_soc=p.start_soc)
    assert min(dark.min_soc, *[c.soc_evening for c in dark.camps]) >= floor - 0.005
