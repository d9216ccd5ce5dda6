"""The planning problem: the race's inputs assembled and checked against each other (the
grid, the race calendar, the control stops' closing clocks), what the controller, the
estimator and the simulator all work on."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from strategist.config import EventConfig, PlannerSettings, VehicleConfig
from strategist.errors import InputError
from strategist.model.racetime import RaceCalendar
from strategist.model.route import PlanningGrid, Route, build_grid
from strategist.model.weather import ClearSkyWeather, Weather

__all__ = ["PlanningProblem", "prepare", "load_race"]


@dataclass
class PlanningProblem:
    """Everything a solve needs, assembled and validated."""

    event: EventConfig
    vehicle: VehicleConfig
    route: Route
    weather: Weather
    settings: PlannerSettings
    calendar: RaceCalendar
    grid: PlanningGrid
    stop_close_clock_s: np.ndarray

    @property
    def start_soc(self) -> float:
        return self.event.start_soc if self.event.start_soc is not None else self.vehicle.battery.soc_max


def prepare(event: EventConfig, vehicle: VehicleConfig, route: Route, weather: Weather | None = None,
            settings: PlannerSettings | None = None) -> PlanningProblem:
    """Validate the inputs against each other and cut the planning grid.

    The finish is the event's ``finish_km``, or where the route passes its
    ``finish_lat``/``finish_lon`` (within 3 km; the pass after the last control stop where
    the route passes it twice), or else the route's end.
    """
    settings = settings or PlannerSettings()
    weather = weather or ClearSkyWeather()
    calendar = RaceCalendar.from_event(event)
    finish_m = route.length_m if event.finish_km is None else event.finish_km * 1000.0
    if event.finish_lat is not None and event.finish_lon is not None:
        from strategist.model.matching import place_on_route

        last_stop_m = max((s.km * 1000.0 for s in event.control_stops), default=None)
        try:
            finish_m, _ = place_on_route(route, event.finish_lat, event.finish_lon, name="finish",
                                         after_m=last_stop_m)
        except InputError as exc:
            raise InputError(f"{exc.reason} (finish_lat {event.finish_lat}, finish_lon {event.finish_lon} on "
                             f"route {route.name!r})", field="finish_lat") from None
        if finish_m < 1000.0:
            raise InputError(f"finish_lat {event.finish_lat}, finish_lon {event.finish_lon} lies at km "
                             f"{finish_m / 1000:.2f} of route {route.name!r}, its start (lat, lon swapped, or the "
                             "route reversed?)", field="finish_lat")
    if finish_m > route.length_m + 1.0:
        raise InputError(f"finish_km {event.finish_km} lies beyond the end of route {route.name!r} "
                         f"(km {route.length_m / 1000:.1f})", field="finish_km")
    for st in event.control_stops:
        if st.km * 1000.0 >= finish_m:
            raise InputError(f"control stop {st.name!r} at km {st.km} is not before the finish "
                             f"(km {finish_m / 1000:.1f} on route {route.name!r})", field="control_stops")
    grid = build_grid(route, step_m=settings.step_km * 1000.0, stops_m=[s.km * 1000.0 for s in event.control_stops],
                      stop_names=[s.name for s in event.control_stops],
                      stop_duration_s=[s.duration_min * 60.0 for s in event.control_stops], finish_m=finish_m,
                      car_max_speed_ms=vehicle.max_speed_ms, max_grade=settings.max_grade)
    close = np.array([calendar.clock_at(event.localize(s.closes)) if s.closes is not None else np.inf
                      for s in event.control_stops])
    return PlanningProblem(event, vehicle, route, weather, settings, calendar, grid, close)


def load_race(event=None, vehicle=None, route=None, *, stops=None, speed_limits=None
              ) -> tuple[EventConfig, VehicleConfig, Route]:
    """The event, car and route from their files (None: the embedded defaults), as
    ``strategist plan`` and the service take them.

    The event's control stops are at its km on the route, except:

    - ``stops``: the stops file's places replace them, put on the route by coordinates
      (within 3 km); its last place is the finish (the event's ``finish_km``) when it lies
      within 50 km of the route's end or its name says so (see
      :func:`strategist.model.matching.stops_and_finish_from_places`);
    - a ``route`` other than the embedded default, where every stop of the event has
      ``lat``/``lon`` (the shipped ``configs/events/bwsc-*.toml``): each stop is moved to
      where that route passes its coordinates (within 3 km), keeping its duration and
      closing time (:func:`strategist.model.matching.event_on_route`).

    ``speed_limits``: a table of ``from_km, to_km, limit_kmh`` written onto the route.
    """
    from strategist.config import default_config, is_default_config, load_event, load_vehicle
    from strategist.model.route import load_route

    ev, car, road = load_event(event), load_vehicle(vehicle), load_route(route)
    if speed_limits:
        from strategist.iotools.speed_limits import apply_speed_limits, read_speed_limits

        road = apply_speed_limits(road, read_speed_limits(speed_limits))
    if stops:
        from strategist.iotools.places import read_places
        from strategist.model.matching import event_with_places

        ev = event_with_places(ev, road, read_places(stops), source=str(stops))
    elif not is_default_config("route", route):
        from strategist.model.matching import event_on_route

        ev = event_on_route(ev, road, source=str(event or default_config("event")))
    return ev, car, road
