"""A study's results: DIR/results.parquet (one row per case, rewritten atomically as cases
finish, read back to resume) and DIR/summary.png (driving time against each varied key)."""

from __future__ import annotations

import math
import os
import statistics
import time
from pathlib import Path
from typing import Any

from strategist.errors import InputError

from .study import Study

__all__ = ["ResultsStore", "RESULT_COLUMNS", "FAILED", "plot_summary"]

FAILED = "failed"
"""Status of a case that produced no result (an error, or its worker died): the message says why."""

RESULT_COLUMNS = {
    "plan": ("status", "message", "driving_time_h", "finish_time", "min_soc", "final_soc", "solve_time_s",
             "iterations", "constant_speed_baseline_h", "wall_s", "worker"),
    "race": ("status", "message", "driving_time_h", "finish_time", "min_soc", "finished", "regret_pct", "replans",
             "solve_time_s", "wall_s", "worker"),
}
"""Columns after ``case_id`` and the varied keys, by mode (times in h or s, as named)."""

RESULTS_FILE = "results.parquet"
SUMMARY_FILE = "summary.png"


class ResultsStore:
    """The rows of a study's results, on disk under ``out``.

    ``flush_every`` cases or ``flush_s`` seconds after the last write, the whole table is
    written to a temporary file and moved over ``results.parquet`` (``os.replace``): a
    study killed at any moment leaves the last complete table, losing at most the cases
    since."""

    def __init__(self, out: Path, study: Study, *, flush_every: int = 4, flush_s: float = 30.0):
        self.out = Path(out)
        self.study = study
        self.path = self.out / RESULTS_FILE
        self.flush_every = flush_every
        self.flush_s = flush_s
        self.columns = ("case_id", *study.keys, *RESULT_COLUMNS[study.mode])
        self.rows: dict[str, dict[str, Any]] = {}
        self._unsaved = 0
        self._saved_at = time.monotonic()
        self._load()

    # ------------------------------------------------------------------ resume
    def _load(self) -> None:
        for stale in self.out.glob(f".{self.path.name}.*.tmp"):  # a write cut short by a kill
            stale.unlink(missing_ok=True)
        if not self.path.exists():
            return
        import pyarrow.parquet as pq

        try:
            rows = pq.read_table(self.path).to_pylist()
        except Exception as exc:  # noqa: BLE001 - any unreadable file is the same message
            raise InputError(f"cannot read the results of a previous run ({type(exc).__name__}: {exc}); "
                             "move it away or use another --out", source=str(self.path)) from None
        ids = self.study.by_id
        foreign = [r.get("case_id") for r in rows if r.get("case_id") not in ids]
        if foreign:
            raise InputError(f"holds {len(foreign)} of {len(rows)} cases that are not in this study (another "
                             "study, or its [base], files or values changed since): use another --out, or move "
                             "the file away", source=str(self.path))
        self.rows = {r["case_id"]: r for r in rows}

    def done(self, retry_failed: bool = False) -> set[str]:
        """Ids of the cases that need no run (with ``retry_failed``, failed ones do)."""
        return {cid for cid, r in self.rows.items() if not (retry_failed and r.get("status") == FAILED)}

    # ------------------------------------------------------------------ writing
    def add(self, case, outcome: dict[str, Any]) -> dict[str, Any]:
        row = {"case_id": case.case_id, **case.values}
        row.update({c: outcome.get(c) for c in RESULT_COLUMNS[self.study.mode]})
        self.rows[case.case_id] = row
        self._unsaved += 1
        if self._unsaved >= self.flush_every or time.monotonic() - self._saved_at >= self.flush_s:
            self.save()
        return row

    def ordered(self) -> list[dict[str, Any]]:
        order = {c.case_id: c.index for c in self.study.cases}
        return sorted(self.rows.values(), key=lambda r: order.get(r["case_id"], math.inf))

    def save(self) -> Path:
        import pyarrow as pa
        import pyarrow.parquet as pq

        rows = [{c: r.get(c) for c in self.columns} for r in self.ordered()]
        table = pa.Table.from_pylist(rows) if rows else pa.table({c: pa.array([], pa.null()) for c in self.columns})
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        pq.write_table(table, tmp)
        os.replace(tmp, self.path)
        self._unsaved = 0
        self._saved_at = time.monotonic()
        return self.path


# ---------------------------------------------------------------------- the plot
def _scaled(key: str, values: list) -> tuple[list, str]:
    """Values in readable units for an axis (J as MJ, W as kW) and the axis label."""
    nums = [v for v in values if isinstance(v, (int, float)) and not isinstance(v, bool)]
    if nums and key.endswith("_j") and max(abs(v) for v in nums) >= 1e5:
        return [v / 1e6 if v in nums else v for v in values], f"{key} (MJ)"
    if nums and key.endswith("_w") and max(abs(v) for v in nums) >= 1e4:
        return [v / 1e3 if v in nums else v for v in values], f"{key} (kW)"
    return values, key


def _fmt(key: str, v: Any) -> str:
    """A value as a legend shows it (in the axis' units)."""
    if isinstance(v, str) and Path(v).suffix.lower() in (".toml", ".csv", ".tsv", ".txt", ".json", ".gpx"):
        return Path(v).stem  # a file option: its name says enough
    if hasattr(v, "isoformat"):
        return v.strftime("%d %b %H:%M") if hasattr(v, "hour") and hasattr(v, "day") else v.isoformat()
    (x,), label = _scaled(key, [v])
    unit = label[len(key):].strip(" ()")
    return f"{x:g} {unit}".strip() if isinstance(x, float) else str(x)


def _date_axis(ax, values: list) -> None:
    """Dates on the x axis: a tick at each value studied (up to 10), as day and month
    (and time of day where the values differ in it)."""
    import matplotlib.dates as mdates

    distinct = sorted(set(values))
    times = {v.time() for v in distinct if hasattr(v, "hour")}
    if len(distinct) <= 10:
        ax.set_xticks(distinct)
    ax.xaxis.set_major_formatter(mdates.DateFormatter("%d %b" if len(times) <= 1 else "%d %b %H:%M"))
    ax.tick_params(axis="x", labelrotation=20)


def _finite(y) -> bool:
    return y is not None and math.isfinite(y)


def plot_summary(rows: list[dict[str, Any]], keys: tuple[str, ...], path: Path, *, title: str = "",
                 mode: str = "plan") -> Path:
    """Driving time against each varied key: one panel per key, a line per combination of
    the other keys (more than 8: thin grey lines and their median in bold); cases without
    a driving time (no plan, did not finish, failed) are red crosses along the top."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(keys)
    cols = min(n, 2)
    nrows = math.ceil(n / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(6.6 * cols, 4.4 * nrows), squeeze=False)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    # each key's values in study order (the order of its [vary] list)
    order = {k: list(dict.fromkeys(_fmt(k, r.get(k)) for r in rows)) for k in keys}
    missing = sum(1 for r in rows if not _finite(r.get("driving_time_h")))
    for ax, key in zip(axes.flat, keys):
        raw = [r.get(key) for r in rows]
        dates = all(hasattr(x, "year") for x in raw)
        numeric = dates or all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in raw)
        cats = None if numeric else order[key]

        def x_of(r, key=key, cats=cats, dates=dates):
            v = r.get(key)
            return cats.index(_fmt(key, v)) if cats else (_scaled(key, [v])[0][0] if not dates else v)

        others = [k for k in keys if k != key]
        groups: dict[tuple, list] = {}
        for r in rows:
            groups.setdefault(tuple(order[k].index(_fmt(k, r.get(k))) for k in others), []).append(r)
        many = len(groups) > 8
        for gkey, grows in sorted(groups.items()):
            grows = sorted(grows, key=x_of)
            good = [(x_of(r), r["driving_time_h"]) for r in grows if _finite(r.get("driving_time_h"))]
            label = ", ".join(order[k][i] for k, i in zip(others, gkey)) if others and not many else None
            if good:
                style = dict(color="0.65", lw=0.8, ms=2.5, alpha=0.7) if many else dict(lw=1.8, ms=5)
                ax.plot(*zip(*good), "o-", label=label, **style)
            bad = [x_of(r) for r in grows if not _finite(r.get("driving_time_h"))]
            if bad:
                ax.plot(bad, [0.95] * len(bad), "x", color="tab:red", ms=9, mew=2, transform=ax.get_xaxis_transform())
        if many:  # an ensemble: the median over the other keys' combinations, bold
            by_x: dict = {}
            for r in rows:
                if _finite(r.get("driving_time_h")):
                    by_x.setdefault(x_of(r), []).append(r["driving_time_h"])
            mx = sorted(by_x)
            ax.plot(mx, [statistics.median(by_x[x]) for x in mx], "o-", color="tab:blue", lw=2.4, ms=5,
                    label=f"median of {len(groups)}")
        if cats:
            ax.set_xticks(range(len(cats)), cats, rotation=20 if max(map(len, cats)) > 10 else 0,
                          ha="right" if max(map(len, cats)) > 10 else "center")
            ax.set_xlim(-0.4, len(cats) - 0.6)
        elif dates:
            _date_axis(ax, raw)
        elif all(isinstance(x, int) for x in raw):
            from matplotlib.ticker import MaxNLocator

            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel(_scaled(key, raw)[1] if not cats else key)
        ax.set_ylabel("driving time (h)")
        ax.grid(alpha=0.3)
        if missing:
            ax.text(0.01, 0.99, f"x: {missing} case{'s' * (missing != 1)} without a driving time "
                                f"({'did not finish or failed' if mode == 'race' else 'no plan or failed'})",
                    transform=ax.transAxes, va="top", fontsize=8, color="tab:red")
        if ax.get_legend_handles_labels()[0] and (others or many):
            ax.legend(fontsize=8, title=None if many else ", ".join(_scaled(k, [])[1] for k in others),
                      title_fontsize=8, loc="best")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
