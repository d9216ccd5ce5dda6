"""An ensemble forecast as data: N members on the same sites and periods, and their mean.

The readers of ensemble formats (:mod:`strategist.iotools.openmeteo_ensemble`,
:mod:`strategist.iotools.member_table`) parse each member into its own
:class:`~strategist.iotools.forecast_data.ForecastData` and hand them to
:func:`ensemble_data`, which checks that they share their sites and periods (an
ensemble's members are runs of one forecast, evaluated member against member) and
returns their mean, with the members attached:

- irradiance: the members' mean GHI (and DNI, DHI where every member has them; else the
  mean is split like the members, by the weather's decomposition model), and the
  members' 10th and 90th percentiles of GHI period by period as ``ghi10``/``ghi90``
  (so ``--scenario p10`` and the P10 risk read an ensemble as they read Solcast);
- wind: the mean of the members' east and north components; temperature: the mean.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..errors import InputError
from .forecast_data import ForecastData, ForecastSite, _epoch_s, _fmt_time

__all__ = ["ensemble_data", "MIN_MEMBERS", "SITE_MATCH_DEG"]

MIN_MEMBERS = 2
SITE_MATCH_DEG = 1e-4
"""Two members' sites are the same place when their coordinates agree this closely."""


def _wind_uv(speed, from_deg) -> tuple[np.ndarray, np.ndarray]:
    frm = np.radians(from_deg)
    return -speed * np.sin(frm), -speed * np.cos(frm)


def _match_sites(ref: ForecastData, member: ForecastData, name: str, ref_name: str, source: str) -> list[ForecastSite]:
    """The member's sites in the order of the reference member's (an InputError naming
    the member if it lacks one, or has one more)."""
    out = []
    for s in ref.sites:
        d = [abs(m.latitude - s.latitude) + abs(m.longitude - s.longitude) for m in member.sites]
        j = int(np.argmin(d))
        if d[j] > SITE_MATCH_DEG:
            raise InputError(f"member {name!r} has no {s.label} (member {ref_name!r} has); the members of an ensemble "
                             "must forecast the same sites", source=source, field="latitude")
        out.append(member.sites[j])
    if len(member.sites) != len(ref.sites):
        raise InputError(f"member {name!r} has {len(member.sites)} sites, member {ref_name!r} {len(ref.sites)}; the "
                         "members of an ensemble must forecast the same sites", source=source, field="latitude")
    return out


def _check_periods(ref: ForecastSite, site: ForecastSite, name: str, ref_name: str, source: str) -> None:
    if ref.period_end.equals(site.period_end) and ref.period_start.equals(site.period_start):
        return
    a, b = _epoch_s(ref.period_end), _epoch_s(site.period_end)
    n = min(len(a), len(b))
    i = int(np.argmax(a[:n] != b[:n])) if np.any(a[:n] != b[:n]) else n
    at = f"period ending {_fmt_time(site.period_end[i])}" if i < len(b) else f"its end ({len(b)} periods for {len(a)})"
    raise InputError(f"member {name!r}, {site.label}: its periods differ from member {ref_name!r}'s at {at}; the "
                     "members of an ensemble must share their periods", source=source, field="period_end")


def _mean_site(sites: list[ForecastSite]) -> ForecastSite:
    s0 = sites[0]

    def stack(attr):
        vals = [getattr(s, attr) for s in sites]
        return None if any(v is None for v in vals) else np.stack(vals)

    ghi, dni, dhi = stack("ghi"), stack("dni"), stack("dhi")
    wind = {}
    if all(s.has_wind for s in sites):
        u, v = _wind_uv(stack("wind_speed"), stack("wind_direction"))
        um, vm = u.mean(axis=0), v.mean(axis=0)
        wind = {"wind_speed": np.hypot(um, vm), "wind_direction": np.degrees(np.arctan2(-um, -vm)) % 360.0}
    temp = stack("temp_air")
    return ForecastSite(latitude=s0.latitude, longitude=s0.longitude, period_start=s0.period_start,
                        period_end=s0.period_end, ghi=ghi.mean(axis=0),
                        dni=None if dni is None else dni.mean(axis=0), dhi=None if dhi is None else dhi.mean(axis=0),
                        ghi10=np.percentile(ghi, 10.0, axis=0), ghi90=np.percentile(ghi, 90.0, axis=0),
                        temp_air=None if temp is None else temp.mean(axis=0), met_time=s0.met_time, name=s0.name,
                        **wind)


def ensemble_data(members: Sequence[ForecastData], names: Sequence[str], *, source: str = "forecast",
                  provider: str = "ensemble") -> ForecastData:
    """The members' mean as :class:`ForecastData`, the members attached (see the module).

    Parameters
    ----------
    members : sequence of ForecastData
        One per member, each on the same sites (in any order) and periods.
    names : sequence of str
        The members' names, unique.
    """
    members, names = list(members), [str(n) for n in names]
    if len(members) < MIN_MEMBERS:
        raise InputError(f"an ensemble needs at least {MIN_MEMBERS} members, this one has {len(members)}",
                         source=source, field="member")
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise InputError(f"member {dup!r} appears twice", source=source, field="member")
    ref = members[0]
    aligned = [list(ref.sites)]
    for m, name in zip(members[1:], names[1:]):
        sites = _match_sites(ref, m, name, names[0], source)
        for r, s in zip(ref.sites, sites):
            _check_periods(r, s, name, names[0], source)
        aligned.append(sites)
    mean = tuple(_mean_site([a[i] for a in aligned]) for i in range(len(ref.sites)))
    ordered = tuple(m if list(m.sites) == a else ForecastData(tuple(a), source=m.source, provider=m.provider)
                    for a, m in zip(aligned, members))
    return ForecastData(mean, source=source, provider=provider, metadata={"members": len(members)}, members=ordered,
                        member_names=tuple(names))
