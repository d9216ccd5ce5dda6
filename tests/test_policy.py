"""The re-plan policy (strategist.controller.policy): every rule of when the loop re-plans
in one place, each checked on the facts the estimator reports."""

from __future__ import annotations

import datetime as dt

import pandas as pd
import pytest

from strategist.config import ReplanSchedule, load_event
from strategist.controller.policy import SCHEDULE_CHOICES, SCHEDULES, Reason, ReplanPolicy, Trigger, schedule_named
from strategist.model.racetime import RaceCalendar


@pytest.fixture(scope="module")
def calendar():
    return RaceCalendar.from_event(load_event())


def test_daily_times_fire_once_each_when_the_clock_passes_them(calendar):
    policy = ReplanPolicy(ReplanSchedule(daily_times=[dt.time(7, 30), dt.time(12, 0)]), calendar)
    day = calendar.opens[1].normalize()
    at = lambda h, m=0: day + pd.Timedelta(hours=h, minutes=m)  # noqa: E731
    assert policy.daily(at(7, 0), at(7, 29)) == []
    assert policy.daily(at(7, 29), at(7, 31)) == [Reason(Trigger.DAILY, "07:30")]
    assert policy.daily(at(7, 30), at(7, 31)) == []  # passed already
    assert [str(r) for r in policy.daily(at(6), at(13))] == ["schedule:07:30", "schedule:12:00"]
    assert policy.daily(None, at(13)) == []  # the first record sets nothing off


def test_stop_arrivals_forecasts_and_deviations_follow_their_switches(calendar):
    off = ReplanPolicy(SCHEDULES["daily"], calendar)
    on = ReplanPolicy(SCHEDULES["adaptive"], calendar)
    assert off.control_stop("Katherine") is None and str(on.control_stop("Katherine")) == "control-stop:Katherine"
    assert off.forecast() is None and ReplanPolicy(load_event().replan, calendar).forecast() == Reason(Trigger.FORECAST)
    t = calendar.opens[0] + pd.Timedelta(hours=2)
    assert off.soc_deviation(-0.2, t) is None  # no deviation rule
    assert on.soc_deviation(-0.03, t) is None  # within 4 %
    assert on.soc_deviation(float("nan"), t) is None  # off the plan
    assert str(on.soc_deviation(-0.05, t)) == "soc-deviation:-0.050"
    # At most every 20 min.
    assert on.soc_deviation(-0.06, t + pd.Timedelta(minutes=19)) is None
    assert on.soc_deviation(+0.06, t + pd.Timedelta(minutes=20)) == Reason(Trigger.SOC_DEVIATION, "+0.060")


def test_the_names_are_the_policy_s():
    event = load_event().replan
    assert schedule_named("event", event) is event
    assert [schedule_named(n, event) for n in SCHEDULE_CHOICES[1:]] == list(SCHEDULES.values())
    with pytest.raises(ValueError, match="replan must be one of event, never, daily"):
        schedule_named("hourly", event)


def test_the_floor_guard_replans_a_plan_its_error_has_overtaken(calendar):
    """In every schedule but ``never``: an SoC below the plan by half the plan's margin
    over the floor there (at least 0.02) re-plans, at most every min_interval_min."""
    from strategist.controller.policy import FLOOR_GUARD_MIN_SOC, FLOOR_GUARD_SHARE

    daily = ReplanPolicy(SCHEDULES["daily"], calendar)
    never = ReplanPolicy(SCHEDULES["never"], calendar)
    t = calendar.opens[0] + pd.Timedelta(hours=3)
    margin = 0.4
    edge = FLOOR_GUARD_SHARE * margin
    assert daily.floor_guard(-0.9 * edge, margin, t) is None
    assert daily.floor_guard(+0.5, margin, t) is None  # above the plan: no danger
    assert daily.floor_guard(float("nan"), margin, t) is None and daily.floor_guard(None, margin, t) is None
    assert never.floor_guard(-0.5, margin, t) is None  # the open loop stays open
    assert daily.floor_guard(-1.1 * edge, margin, t).trigger is Trigger.FLOOR_GUARD
    minutes = SCHEDULES["daily"].min_interval_min
    assert daily.floor_guard(-0.5, margin, t + pd.Timedelta(minutes=minutes - 1)) is None
    assert daily.floor_guard(-0.5, margin, t + pd.Timedelta(minutes=minutes)) is not None
    # At the floor, noise does not re-plan: the least error is FLOOR_GUARD_MIN_SOC.
    late = t + pd.Timedelta(hours=3)
    assert daily.floor_guard(-0.9 * FLOOR_GUARD_MIN_SOC, 0.0, late) is None
    assert daily.floor_guard(-1.1 * FLOOR_GUARD_MIN_SOC, 0.0, late) is not None
    assert ReplanSchedule().floor_guard and not SCHEDULES["never"].floor_guard
