"""Generators of forecast files for the tests: Solcast- and Open-Meteo-shaped, from one
synthetic "true" weather.

The truth is a :class:`SyntheticWeather` (the Weather protocol): pvlib's clear sky times
a clear-sky index field ``K(lat, lon, t)`` (the beam index is ``K**beam_exponent``, the
diffuse what is left of the global), a wind field and a temperature field. The
generators *measure* it as each provider reports: Solcast, 30-min means ending at
``period_end`` (UTC, ``...0000000Z``), integers for irradiance, one record per site;
Open-Meteo, means over the preceding hour (or 15 min) for radiation and instantaneous
wind (km/h by default) and temperature at the label, labels in local time without an
offset, coordinates snapped to the model grid, a ``*_units`` block. Means are taken on
1-min samples of the truth.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Callable

import numpy as np
import pandas as pd
import pvlib

from strategist.model.weather import ClearSkyWeather

SAMPLE_S = 60.0
TZ = "Australia/Darwin"


def epoch_s(times) -> np.ndarray:
    idx = pd.DatetimeIndex(times)
    idx = idx.tz_localize("UTC") if idx.tz is None else idx.tz_convert("UTC")
    return idx.as_unit("ns").asi8 / 1e9


def local_solar_hour(lon, t_s):
    return ((np.asarray(t_s) % 86400.0) / 3600.0 + np.asarray(lon) / 15.0) % 24.0


def one(lat, lon, t):
    return np.ones(np.broadcast(lat, lon, t).shape)


@dataclass
class SyntheticWeather:
    """The "true" weather the fixtures encode. ``k``: clear-sky index field; ``wind_uv``:
    the air's east/north velocity, m/s; ``temp``: degC; all ``f(lat, lon, t_epoch_s)``."""

    k: Callable = one
    beam_exponent: float = 2.0
    wind_uv: Callable | None = None
    temp: Callable | None = None
    name: str = "synthetic truth"

    def __post_init__(self):
        self.clear = ClearSkyWeather()

    def indices(self, lat, lon, t_s):
        k = np.clip(np.asarray(self.k(lat, lon, t_s), dtype=float), 0.0, 1.0)
        return k, k**self.beam_exponent

    def irradiance(self, latitude, longitude, times, solar_position):
        lat, lon = np.asarray(latitude, dtype=float), np.asarray(longitude, dtype=float)
        cs = self.clear.irradiance(lat, lon, times, solar_position)
        k, kb = self.indices(lat, lon, epoch_s(times))
        cosz = np.clip(np.cos(np.radians(solar_position["apparent_zenith"].to_numpy())), 0.0, None)
        ghi = k * cs["ghi"]
        dni = kb * cs["dni"]
        return {"ghi": ghi, "dni": dni, "dhi": np.clip(ghi - dni * cosz, 0.0, None)}

    def wind(self, latitude, longitude, times):
        if self.wind_uv is None:
            return None
        u, v = self.wind_uv(np.asarray(latitude, float), np.asarray(longitude, float), epoch_s(times))
        u, v = np.broadcast_to(u, (len(times),)), np.broadcast_to(v, (len(times),))
        return np.hypot(u, v), np.degrees(np.arctan2(-u, -v)) % 360.0

    def air_temperature(self, latitude, longitude, times):
        if self.temp is None:
            return None
        return np.broadcast_to(self.temp(np.asarray(latitude, float), np.asarray(longitude, float), epoch_s(times)),
                               (len(times),)).astype(float)


class DarkWeather:
    """No sun, no wind: every joule comes from the pack."""

    name = "dark"

    def irradiance(self, latitude, longitude, times, solar_position):
        z = np.zeros(len(times))
        return {"ghi": z, "dni": z, "dhi": z}

    def wind(self, latitude, longitude, times):
        return None

    def air_temperature(self, latitude, longitude, times):
        return None


# ----------------------------------------------------------------------------- truths
def _bump(x, centre, width):
    return np.exp(-0.5 * ((x - centre) / width) ** 2)


def _day_index(t_s, first_day="2025-08-24"):
    t0 = pd.Timestamp(first_day, tz=TZ).timestamp()
    return np.floor((np.asarray(t_s) - t0) / 86400.0)


def realistic_truth() -> SyntheticWeather:
    """An August week on the Stuart Highway: a cloud band over the centre on day 2 that
    drifts south, afternoon cumulus around Alice Springs on day 3, a front over South
    Australia on day 5; south-east trades in the north turning westerly in the south,
    stronger in the afternoon; warm north, cool south, a daily cycle."""

    def k(lat, lon, t):
        lat, t = np.asarray(lat, float), np.asarray(t, float)
        day = _day_index(t)
        frac = (np.asarray(t) - pd.Timestamp("2025-08-24", tz=TZ).timestamp()) / 86400.0
        hour = local_solar_hour(lon, t)
        band_centre = -17.0 - 3.0 * (frac - 1.5)  # drifts ~3 degrees south per day
        cloud = 0.5 * _bump(lat, band_centre, 1.8) * _bump(frac, 1.55, 0.45)
        cumulus = 0.25 * _bump(lat, -23.7, 1.5) * (day == 2) * _bump(hour, 15.0, 2.0)
        front = 0.55 * _bump(lat, -32.0, 2.0) * _bump(frac, 4.5, 0.5)
        return np.clip(1.0 - cloud - cumulus - front, 0.05, 1.0)

    def wind_uv(lat, lon, t):
        lat = np.asarray(lat, float)
        hour = local_solar_hour(lon, t)
        gust = 1.0 + 0.3 * np.cos(2 * np.pi * (hour - 15.0) / 24.0)
        south = 1.0 / (1.0 + np.exp(-(-(lat) - 28.0) / 1.5))  # 0 in the north, 1 south of ~28 S
        # South-easterly trades (blowing from 130 deg) -> westerlies (from 280 deg).
        sp_n, fr_n = 5.5, np.radians(130.0)
        sp_s, fr_s = 6.5, np.radians(280.0)
        u = (1 - south) * (-sp_n * np.sin(fr_n)) + south * (-sp_s * np.sin(fr_s))
        v = (1 - south) * (-sp_n * np.cos(fr_n)) + south * (-sp_s * np.cos(fr_s))
        return u * gust, v * gust

    def temp(lat, lon, t):
        lat = np.asarray(lat, float)
        mean = 26.0 + 0.55 * (lat + 12.5)
        return mean + 7.0 * np.cos(2 * np.pi * (local_solar_hour(lon, t) - 15.0) / 24.0)

    return SyntheticWeather(k=k, beam_exponent=2.0, wind_uv=wind_uv, temp=temp, name="realistic truth")


def halved_day_truth(day: int = 2, factor: float = 0.5) -> SyntheticWeather:
    """Clear sky except one local day (0-based from 24 Aug) with ``factor`` times the sun
    (global, direct and diffuse alike); calm, no temperature."""

    def k(lat, lon, t):
        d = _day_index(t)
        return np.where(d == day, factor, 1.0) * np.ones(np.broadcast(lat, lon, t).shape)

    return SyntheticWeather(k=k, beam_exponent=1.0, name=f"day {day + 1} at {factor:g} sun")


# ----------------------------------------------------------------------------- sampling
def _period_means(weather: SyntheticWeather, lat: float, lon: float, start_s: np.ndarray, length_s: float):
    """Means over [start, start + length] of ghi, dni, dhi, u, v, temp (1-min samples)."""
    n_sub = int(round(length_s / SAMPLE_S))
    off = (np.arange(n_sub) + 0.5) * SAMPLE_S
    ts = (start_s[:, None] + off[None, :]).ravel()
    times = pd.to_datetime(ts, unit="s", utc=True)
    la, lo = np.full(ts.size, lat), np.full(ts.size, lon)
    pos = pvlib.solarposition.get_solarposition(times, la, lo)
    irr = weather.irradiance(la, lo, times, pos)
    out = {k: np.asarray(irr[k], float).reshape(-1, n_sub).mean(axis=1) for k in ("ghi", "dni", "dhi")}
    if weather.wind_uv is not None:
        u, v = weather.wind_uv(la, lo, ts)
        out["u"] = np.broadcast_to(u, ts.shape).reshape(-1, n_sub).mean(axis=1)
        out["v"] = np.broadcast_to(v, ts.shape).reshape(-1, n_sub).mean(axis=1)
    if weather.temp is not None:
        out["temp"] = np.broadcast_to(weather.temp(la, lo, ts), ts.shape).reshape(-1, n_sub).mean(axis=1)
    return out


def _speed_dir(u, v):
    return np.hypot(u, v), np.degrees(np.arctan2(-u, -v)) % 360.0


def route_sites(route, every_km: float = 250.0, first_km: float = 0.0, last_km: float | None = None):
    """(name, lat, lon) of forecast sites every ``every_km`` along a route."""
    end = route.length_m / 1000.0 if last_km is None else last_km
    kms = np.arange(first_km, end + 1e-6, every_km)
    if end - kms[-1] > 0.3 * every_km:
        kms = np.append(kms, end)
    lat, lon = route.position_at(kms * 1000.0)
    return [(f"km {k:.0f}", round(float(a), 4), round(float(b), 4)) for k, a, b in zip(kms, lat, lon)]


def event_window(first_day="2025-08-24", last_day="2025-08-31"):
    """UTC start and end of the local days of the event (midnight to midnight)."""
    start = pd.Timestamp(first_day, tz=TZ).tz_convert("UTC")
    end = (pd.Timestamp(last_day, tz=TZ) + pd.Timedelta(days=1)).tz_convert("UTC")
    return start, end


# ----------------------------------------------------------------------------- Solcast
def solcast_records(weather: SyntheticWeather, lat: float, lon: float, start: pd.Timestamp, end: pd.Timestamp,
                    period_min: int = 30, percentiles: bool = True) -> list[dict]:
    """Solcast radiation-and-weather forecast records for one site, oldest first."""
    length = period_min * 60.0
    starts = np.arange(start.timestamp(), end.timestamp() - 1e-6, length)
    m = _period_means(weather, lat, lon, starts, length)
    recs = []
    for i, s in enumerate(starts):
        pe = pd.Timestamp(s + length, unit="s", tz="UTC")
        r = {"ghi": int(round(m["ghi"][i])), "dni": int(round(m["dni"][i])), "dhi": int(round(m["dhi"][i]))}
        if percentiles:
            r["ghi90"] = int(round(min(1.08 * m["ghi"][i], m["ghi"][i] + 60)))
            r["ghi10"] = int(round(0.75 * m["ghi"][i]))
        if "temp" in m:
            r["air_temp"] = round(float(m["temp"][i]), 1)
        if "u" in m:
            sp, fr = _speed_dir(m["u"][i], m["v"][i])
            r["wind_speed_10m"] = round(float(sp), 1)
            r["wind_direction_10m"] = int(round(fr)) % 360
        r["period_end"] = pe.strftime("%Y-%m-%dT%H:%M:%S.0000000Z")
        r["period"] = f"PT{period_min}M"
        recs.append(r)
    return recs


def solcast_multisite(weather: SyntheticWeather, sites, start: pd.Timestamp, end: pd.Timestamp, **kw) -> dict:
    """The multi-site JSON: {"sites": [{"name", "latitude", "longitude", "forecasts"}]}."""
    return {"sites": [{"name": name, "latitude": lat, "longitude": lon,
                       "forecasts": solcast_records(weather, lat, lon, start, end, **kw)} for name, lat, lon in sites]}


def solcast_csv(records: list[dict], old_style: bool = False, latitude=None, longitude=None) -> str:
    """Solcast CSV text of one site's records (new snake_case or old CamelCase headers)."""
    df = pd.DataFrame.from_records(records)
    cols = ["period_end", "period"] + [c for c in ("air_temp", "dhi", "dni", "ghi", "ghi10", "ghi90",
                                                   "wind_direction_10m", "wind_speed_10m") if c in df.columns]
    df = df[cols]
    if old_style:
        pe = pd.to_datetime(df["period_end"], utc=True, format="ISO8601")
        df.insert(1, "PeriodStart", (pe - pd.Timedelta(minutes=30)).dt.strftime("%Y-%m-%dT%H:%M:%SZ"))
        df["period_end"] = pe.dt.strftime("%Y-%m-%dT%H:%M:%SZ")
        df = df.rename(columns={"period_end": "PeriodEnd", "period": "Period", "air_temp": "AirTemp", "dhi": "Dhi",
                                "dni": "Dni", "ghi": "Ghi", "ghi10": "Ghi10", "ghi90": "Ghi90",
                                "wind_direction_10m": "WindDirection10m", "wind_speed_10m": "WindSpeed10m"})
    if latitude is not None:
        df.insert(0, "longitude", longitude)
        df.insert(0, "latitude", latitude)
    return df.to_csv(index=False)


# ----------------------------------------------------------------------------- Open-Meteo
WIND_FACTORS = {"km/h": 3.6, "m/s": 1.0, "mph": 1.0 / 0.44704, "kn": 1.0 / 0.514444}


def openmeteo_location(weather: SyntheticWeather, lat: float, lon: float, first_day: str, days: int,
                       block: str = "hourly", wind_unit: str = "km/h", temp_unit: str = "°C", grid_deg: float = 0.1,
                       timeformat: str = "iso8601", timezone: str = TZ) -> dict:
    """One Open-Meteo /v1/forecast response (local times, preceding-period radiation means)."""
    step = {"hourly": 3600.0, "minutely_15": 900.0}[block]
    glat = round(round(lat / grid_deg) * grid_deg, 4)
    glon = round(round(lon / grid_deg) * grid_deg, 4)
    t0 = pd.Timestamp(first_day, tz=timezone)
    labels = pd.date_range(t0, t0 + pd.Timedelta(days=days), freq=pd.Timedelta(seconds=step), inclusive="left")
    label_s = epoch_s(labels)
    m = _period_means(weather, glat, glon, label_s - step, step)
    out_block: dict = {}
    if timeformat == "unixtime":
        out_block["time"] = [int(x) for x in label_s]
    else:
        out_block["time"] = [t.strftime("%Y-%m-%dT%H:%M") for t in labels]
    out_block["shortwave_radiation"] = [round(float(x), 1) for x in m["ghi"]]
    out_block["direct_normal_irradiance"] = [round(float(x), 1) for x in m["dni"]]
    out_block["diffuse_radiation"] = [round(float(x), 1) for x in m["dhi"]]
    units = {"time": timeformat, "shortwave_radiation": "W/m²", "direct_normal_irradiance": "W/m²",
             "diffuse_radiation": "W/m²"}
    la, lo = np.full(len(label_s), glat), np.full(len(label_s), glon)
    if weather.temp is not None:
        tc = weather.temp(la, lo, label_s)
        tv = tc if temp_unit == "°C" else tc * 9.0 / 5.0 + 32.0
        out_block["temperature_2m"] = [round(float(x), 1) for x in np.broadcast_to(tv, label_s.shape)]
        units["temperature_2m"] = temp_unit
    if weather.wind_uv is not None:
        u, v = weather.wind_uv(la, lo, label_s)
        sp, fr = _speed_dir(np.broadcast_to(u, label_s.shape), np.broadcast_to(v, label_s.shape))
        out_block["wind_speed_10m"] = [round(float(x), 1) for x in sp * WIND_FACTORS[wind_unit]]
        out_block["wind_direction_10m"] = [int(round(x)) % 360 for x in fr]
        units["wind_speed_10m"] = wind_unit
        units["wind_direction_10m"] = "°"
    offset = int(t0.utcoffset().total_seconds())
    return {"latitude": glat, "longitude": glon, "generationtime_ms": 0.53, "utc_offset_seconds": offset,
            "timezone": timezone, "timezone_abbreviation": t0.strftime("%Z"), "elevation": 120.0,
            f"{block}_units": units, block: out_block}


def openmeteo_multi(weather: SyntheticWeather, sites, first_day: str, days: int, **kw) -> list[dict]:
    """The multi-location response: a JSON list, one response per location."""
    return [openmeteo_location(weather, lat, lon, first_day, days, **kw) for _, lat, lon in sites]


def write_json(path, obj) -> str:
    with open(path, "w") as fh:
        json.dump(obj, fh)
    return str(path)


def set_site_wind(multisite: dict, speed_ms, direction_deg) -> dict:
    """Overwrite the wind of every record of each site of a Solcast multi-site object
    (one speed and direction per site, constant in time); returns the object."""
    for site, sp, fr in zip(multisite["sites"], speed_ms, direction_deg):
        for r in site["forecasts"]:
            r["wind_speed_10m"] = round(float(sp), 1)
            r["wind_direction_10m"] = int(round(float(fr))) % 360
    return multisite


def headwind_stretch(route, from_km: float, to_km: float, speed_ms: float = 10.0,
                     site_kms=None):
    """Sites along the route with a wind blowing straight against the direction of travel
    on [from_km, to_km] and calm elsewhere: (sites, speeds, directions)."""
    if site_kms is None:
        site_kms = np.unique(np.concatenate([np.arange(0.0, from_km - 150.0, 300.0),
                                             np.arange(from_km - 200.0, to_km + 201.0, 100.0),
                                             np.arange(to_km + 500.0, route.length_m / 1000.0 - 1.0, 300.0),
                                             [route.length_m / 1000.0]]))
    kms = np.asarray(site_kms, float)
    lat, lon = route.position_at(kms * 1000.0)
    heading = route.heading_between(np.clip(kms - 1.0, 0, None) * 1000.0,
                                    np.clip(kms + 1.0, None, route.length_m / 1000.0) * 1000.0)
    inside = (kms >= from_km - 1e-6) & (kms <= to_km + 1e-6)
    sites = [(f"km {k:.0f}", round(float(a), 4), round(float(b), 4)) for k, a, b in zip(kms, lat, lon)]
    return sites, np.where(inside, speed_ms, 0.0), np.where(inside, heading % 360.0, 0.0)


def cloud_field_truth(seed: int, first_day: str = "2025-08-24", days: int = 8, low: float = 0.3,
                      cell_deg: float = 1.0, period_s: float = 1800.0, clear_share: float = 0.4) -> SyntheticWeather:
    """Uneven weather: a clear-sky index that changes every ``period_s`` (half hour) and
    from one ``cell_deg`` latitude band to the next (a town and its neighbours), drawn
    from ``low``..1 with a seeded generator; a share of the cells and periods clear.
    Piecewise constant, so a planner's tables must follow real steps in the sun."""
    rng = np.random.default_rng(seed)
    t0 = pd.Timestamp(first_day, tz=TZ).timestamp()
    n_t = int(days * 86400.0 / period_s) + 2
    lat_cells = np.arange(-40.0, -10.0, cell_deg)
    field = rng.uniform(low, 1.0, (len(lat_cells), n_t))
    field[rng.uniform(size=field.shape) < clear_share] = 1.0

    def k(lat, lon, t):
        lat, t = np.broadcast_arrays(np.asarray(lat, float), np.asarray(t, float))
        i = np.clip(((lat - lat_cells[0]) / cell_deg).astype(int), 0, len(lat_cells) - 1)
        j = np.clip(((t - t0) / period_s).astype(int), 0, n_t - 1)
        return field[i, j]

    return SyntheticWeather(k=k, beam_exponent=2.0, name=f"cloud field (seed {seed})")
