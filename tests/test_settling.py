"""SettlingDrag alone: opposes velocity with the terminal-speed damping, then switches off."""

import numpy as np
import pytest
from pydrake.multibody.math import SpatialVelocity
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import SpatialInertia, UnitInertia

from station.settling import SettlingDrag


def _plant_with_ball(mass: float = 0.2) -> tuple[MultibodyPlant, object]:
    plant = MultibodyPlant(0.001)
    body = plant.AddRigidBody("ball", SpatialInertia(mass, [0, 0, 0], UnitInertia.SolidSphere(
        0.02)))
    plant.Finalize()
    return plant, body


def test_drag_opposes_velocity_until_settle_time():
    plant, body = _plant_with_ball(0.2)
    drag = SettlingDrag(plant, bodies=[body], terminal_speed=1.0, until_s=2.0)
    context = drag.CreateDefaultContext()
    velocities = [SpatialVelocity()] * plant.num_bodies()
    velocities[int(body.index())] = SpatialVelocity(w=[0, 0, 0], v=[0.0, 0.0, -1.0])
    drag.body_spatial_velocities_input_port().FixValue(context, velocities)
    (force,) = drag.spatial_forces_output_port().Eval(context)
    assert force.body_index == body.index()
    # At the terminal speed the drag balances gravity: m g upward.
    np.testing.assert_allclose(force.F_Bq_W.translational(), [0, 0, 0.2 * 9.81], rtol=1e-6)
    context.SetTime(2.0)
    assert drag.spatial_forces_output_port().Eval(context) == []


def test_terminal_speed_must_be_positive():
    plant, body = _plant_with_ball()
    with pytest.raises(ZeroDivisionError):
        SettlingDrag(plant, bodies=[body], terminal_speed=0.0, until_s=1.0)
