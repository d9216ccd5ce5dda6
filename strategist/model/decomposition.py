"""The direct/diffuse split of a global-only forecast, by pvlib's decomposition models.

Many ensemble models publish only shortwave (global horizontal) radiation. A forecast
period's mean GHI is spread over the period's substeps as the clear sky goes (the
period's clear-sky index times the clear sky at each substep, as
:class:`strategist.model.forecast.ForecastWeather` evaluates it), each substep is split
by one of pvlib's models, and the period's DNI is the mean of its substeps' DNI:

- ``'erbs'``: :func:`pvlib.irradiance.erbs` (the diffuse fraction from the clearness
  index alone; vectorised over members);
- ``'dirint'``: :func:`pvlib.irradiance.dirint` (DISC with the clearness index's
  variability between neighbouring samples);
- ``'dirindex'``: :func:`pvlib.irradiance.dirindex` (DIRINT scaled so that a clear
  sky gives the clear-sky DNI).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pvlib

from strategist.errors import InputError

__all__ = ["MODELS", "split_dni"]

MODELS = ("erbs", "dirint", "dirindex")
"""The decomposition models a forecast without DNI or DHI can be split with."""


def _check_model(model: str) -> None:
    if model not in MODELS:
        raise InputError(f"unknown decomposition {model!r}; expected one of {', '.join(MODELS)}", field="decomposition")


def split_dni(ghi_w_m2: np.ndarray, zenith_deg: np.ndarray, times: pd.DatetimeIndex, model: str = "erbs", *,
              ghi_clear_w_m2: np.ndarray | None = None, dni_clear_w_m2: np.ndarray | None = None) -> np.ndarray:
    """DNI (W/m2) of instantaneous GHI samples by a decomposition model.

    Parameters
    ----------
    ghi_w_m2 : array, shape (n,) or (members, n)
        Global horizontal irradiance at ``times`` (a row per member).
    zenith_deg : array, shape (n,)
        True (not refraction-corrected) solar zenith, degrees.
    times : pandas.DatetimeIndex, length n
        In time order (DIRINT compares each sample with its neighbours).
    model : {'erbs', 'dirint', 'dirindex'}
    ghi_clear_w_m2, dni_clear_w_m2 : array, shape (n,)
        The clear sky there (for 'dirindex').

    Returns
    -------
    numpy.ndarray, the shape of ``ghi_w_m2``; 0 where the model gives none (the sun low).
    """
    _check_model(model)
    ghi = np.asarray(ghi_w_m2, dtype=float)
    zenith = np.asarray(zenith_deg, dtype=float)
    if model == "erbs":
        dni = pvlib.irradiance.erbs(ghi, zenith, np.asarray(times.day_of_year, dtype=float))["dni"]
        return np.nan_to_num(np.asarray(dni, dtype=float), nan=0.0)
    rows = np.atleast_2d(ghi)
    out = np.empty(rows.shape)
    for i, row in enumerate(rows):
        g = pd.Series(row, index=times)
        if model == "dirint":
            dni = pvlib.irradiance.dirint(g, zenith, times)
        else:
            dni = pvlib.irradiance.dirindex(g, np.asarray(ghi_clear_w_m2, dtype=float),
                                            np.asarray(dni_clear_w_m2, dtype=float), zenith, times)
        out[i] = np.nan_to_num(np.asarray(dni, dtype=float), nan=0.0)
    return out.reshape(ghi.shape)
