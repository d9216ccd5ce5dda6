"""The EVPCM motor-loss term in the race planner (MODEL.md section 5, issue 3).

``configs/vehicles/montalto-2026-evpcm.toml`` is the seed car plus hub-motor copper
losses ``r / K^2 F^2``. Every watt of loss comes out of the same pack and sun, so the
optimal plan must drive slower and take longer, the more so the harder it pushes; the
losses are small (about 1 % at cruise), so the change must be small too.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from strategist.config import load_vehicle
from strategist.model.vehicle import motor_loss_power

EVPCM_CAR = Path(__file__).resolve().parents[1] / "configs" / "vehicles" / "montalto-2026-evpcm.toml"

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def lossy_car():
    return load_vehicle(EVPCM_CAR)


@pytest.fixture(scope="module")
def lossy_plan(defaults, lossy_car):
    from strategist.controller.mpc import plan_race

    event, _, route = defaults
    return plan_race(event, lossy_car, route)


def test_config_is_the_seed_car_plus_losses(defaults, lossy_car):
    plain = defaults[1]
    assert lossy_car.motor.losses.model == "evpcm" and plain.motor.losses.model == "none"
    a, b = plain.model_dump(exclude={"name", "description"}), lossy_car.model_dump(exclude={"name", "description"})
    a["motor"].pop("losses"), b["motor"].pop("losses")
    assert a == b
    # About 1 % of the traction power at an 80 km/h cruise on the flat (the file's comment).
    v = 80 / 3.6
    force = 0.5 * 1.225 * 0.198 * 0.96 * v**2 + 0.005 * 300 * 9.82
    loss = motor_loss_power(force / 300, 0.0, lossy_car)
    assert 0.005 < loss / (force * v) < 0.03


def test_losses_slow_the_plan_down(default_plan, lossy_plan):
    plain, lossy = default_plan, lossy_plan
    assert plain.status == lossy.status == "optimal"
    assert plain.forward_check.passed and lossy.forward_check.passed
    # Longer driving time, lower average and top speeds ...
    assert lossy.driving_time_h > plain.driving_time_h
    assert lossy.totals.average_speed_kmh < plain.totals.average_speed_kmh
    speed_plain, speed_lossy = (p.segments.mean_speed_kmh for p in (plain, lossy))
    assert speed_lossy.max() < speed_plain.max()
    assert np.percentile(speed_lossy, 95) < np.percentile(speed_plain, 95)
    # ... and more energy through the motor for the same distance (the losses), ...
    assert lossy.totals.energy_motor_j > plain.totals.energy_motor_j
    # ... but only a little: copper losses of about 1 % at cruise.
    assert lossy.driving_time_h < 1.03 * plain.driving_time_h
    assert lossy.totals.energy_motor_j < 1.03 * plain.totals.energy_motor_j
