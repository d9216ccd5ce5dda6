"""``strategist evpcm``: the second seed's range and travel-time problems (issue 3)."""

from __future__ import annotations


def add_parser(sub) -> None:
    p = sub.add_parser("evpcm", help="EVPCM range / travel-time problems (Wang & Cassandras)")
    p.set_defaults(run=run)


def run(args) -> int:
    from ..errors import StrategistError

    raise StrategistError("not implemented yet")
