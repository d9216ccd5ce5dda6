"""Regression tests for defects without a better home in the other test files."""

from __future__ import annotations


from strategist.ocp import InitialState


def test_the_baseline_is_searched_again_for_a_new_forecast_or_start_soc(defaults, monkeypatch):
    import strategist.mpc as mpc
    from strategist.weather import ClearSkyWeather

    searched = []

    def fake_search(route, grid, calendar, weather, vehicle, *, start_soc, final_step_m):
        searched.append((weather, start_soc))
        return object()

    monkeypatch.setattr(mpc, "constant_speed_baseline", fake_search)
    st = mpc.Strategist(*defaults)
    start = InitialState(clock_s=0.0, soc=0.95, node=0, from_rest=True)
    first = st._baseline(start)
    assert st._baseline(start) is first and len(searched) == 1  # cached
    new_sky = ClearSkyWeather()
    st.set_weather(new_sky)
    assert st._baseline(start) is not first and searched[-1] == (new_sky, 0.95)
    assert st._baseline(InitialState(clock_s=0.0, soc=0.6, node=0, from_rest=True)) is not st._baseline(start)
    assert [soc for _, soc in searched] == [0.95, 0.95, 0.6, 0.95]
