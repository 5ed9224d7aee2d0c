"""Gentle pouring of the clutter: velocity drag on the objects while they settle.

Released in layers, the top objects of a full tote would fall half a metre and
hit the others at 3 m/s: further in one time step than compliant contact can
stop, so some bounce out. A linear drag that limits the falling speed (like
pouring the objects in slowly) keeps every impact gentle; it switches off at
the end of the settle time, before the task starts.
"""

from pydrake.common.value import AbstractValue
from pydrake.multibody.math import SpatialForce, SpatialVelocity
from pydrake.multibody.plant import ExternallyAppliedSpatialForce, MultibodyPlant
from pydrake.multibody.tree import RigidBody
from pydrake.systems.framework import Context, LeafSystem


class SettlingDrag(LeafSystem):
    """Drag F = -(m g / v_max) v on each object until ``until_s``, then nothing.

    .. pydrake_system::

        name: SettlingDrag
        input_ports:
        - body_spatial_velocities
        output_ports:
        - spatial_forces

    ``v_max`` is the terminal falling speed: an object in free fall approaches it
    and never exceeds it.
    """

    def __init__(self, plant: MultibodyPlant, *, bodies: list[RigidBody], terminal_speed: float,
                 until_s: float):
        super().__init__()
        gravity = float(abs(plant.gravity_field().gravity_vector()[2]))
        self._until = until_s
        self._bodies = [(body.index(), body.default_mass() * gravity / terminal_speed,
                         body.default_com()) for body in bodies]
        self._velocities = self.DeclareAbstractInputPort(
            "body_spatial_velocities", AbstractValue.Make([SpatialVelocity()]))
        self._forces = self.DeclareAbstractOutputPort(
            "spatial_forces", lambda: AbstractValue.Make([ExternallyAppliedSpatialForce()]),
            self._calc_forces)

    def body_spatial_velocities_input_port(self):
        return self._velocities

    def spatial_forces_output_port(self):
        return self._forces

    def _calc_forces(self, context: Context, output: AbstractValue) -> None:
        forces = []
        if context.get_time() < self._until:
            velocities = self._velocities.Eval(context)
            for index, damping, p_BoBcm_B in self._bodies:
                force = ExternallyAppliedSpatialForce()
                force.body_index = index
                force.p_BoBq_B = p_BoBcm_B
                v_WB = velocities[int(index)].translational()
                force.F_Bq_W = SpatialForce(tau=[0.0, 0.0, 0.0], f=-damping * v_WB)
                forces.append(force)
        output.set_value(forces)
