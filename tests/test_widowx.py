"""The WidowX 250 6DOF (wx250s) suction model: structure, limits, self-collision, reach."""

import math

import numpy as np
import pytest
from pydrake.math import RigidTransform
from pydrake.multibody.inverse_kinematics import InverseKinematics
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.multibody.tree import JacobianWrtVariable, JointActuatorIndex
from pydrake.solvers import Solve
from pydrake.systems.framework import DiagramBuilder

from station.models import WIDOWX_SDF

JOINTS = ["waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate"]
LIMITS_DEG = {
    "waist": (-180.0, 180.0),
    "shoulder": (-108.0, 114.0),
    "elbow": (-123.0, 92.0),
    "forearm_roll": (-180.0, 180.0),
    "wrist_angle": (-100.0, 123.0),
    "wrist_rotate": (-180.0, 180.0),
}
LINK_CHAIN = [
    "base_link",
    "shoulder_link",
    "upper_arm_link",
    "upper_forearm_link",
    "lower_forearm_link",
    "wrist_link",
    "gripper_link",
    "suction_tool",
]
HOME_Q = np.array([0.0, -1.85, 1.55, 0.0, 0.8, 0.0])

POS_TOL = 1e-3  # m
ANGLE_TOL = math.radians(2.0)
CONTACT_THRESHOLD = 1e-3  # m; closer than this counts as a collision
# Slack when re-checking IK solutions: solvers meet constraints to about 1e-6..1e-4.
SOLVER_SLACK = 1e-4


class Arm:
    def __init__(self):
        builder = DiagramBuilder()
        self.plant, self.scene_graph = AddMultibodyPlantSceneGraph(builder, time_step=0.001)
        (self.model,) = Parser(self.plant).AddModels(str(WIDOWX_SDF))
        self.plant.WeldFrames(
            self.plant.world_frame(),
            self.plant.GetFrameByName("base_link", self.model),
            RigidTransform(),
        )
        self.plant.Finalize()
        self.diagram = builder.Build()
        self.context = self.diagram.CreateDefaultContext()
        self.plant_context = self.plant.GetMyContextFromRoot(self.context)
        self.sg_context = self.scene_graph.GetMyContextFromRoot(self.context)
        self.tip = self.plant.GetFrameByName("suction_tip", self.model)

    def close_pairs(self, q):
        """Body-name pairs of unfiltered geometry closer than CONTACT_THRESHOLD at q."""
        self.plant.SetPositions(self.plant_context, self.model, q)
        query = self.scene_graph.get_query_output_port().Eval(self.sg_context)
        inspector = query.inspector()

        def body(geometry_id):
            return self.plant.GetBodyFromFrameId(inspector.GetFrameId(geometry_id)).name()

        pairs = [
            (body(r.id_A), body(r.id_B), r.distance)
            for r in query.ComputeSignedDistancePairwiseClosestPoints(CONTACT_THRESHOLD)
            if r.distance < CONTACT_THRESHOLD
        ]
        pairs += [
            (body(p.id_A), body(p.id_B), -p.depth) for p in query.ComputePointPairPenetration()
        ]
        return pairs

    def solve_ik(self, p_W, q_guesses, point_down=True):
        plant = self.plant
        for q0 in q_guesses:
            ik = InverseKinematics(plant, with_joint_limits=True)
            ik.AddPositionConstraint(
                self.tip, np.zeros(3), plant.world_frame(), p_W - POS_TOL, p_W + POS_TOL
            )
            if point_down:
                ik.AddAngleBetweenVectorsConstraint(
                    plant.world_frame(),
                    np.array([0.0, 0.0, -1.0]),
                    self.tip,
                    np.array([0.0, 0.0, 1.0]),
                    0.0,
                    ANGLE_TOL,
                )
            result = Solve(ik.prog(), np.asarray(q0, dtype=float))
            if result.is_success():
                return result.GetSolution(ik.q())
        return None

    def tip_pose(self, q):
        self.plant.SetPositions(self.plant_context, self.model, q)
        return self.plant.CalcRelativeTransform(
            self.plant_context, self.plant.world_frame(), self.tip
        )


@pytest.fixture(scope="module")
def arm():
    return Arm()


def test_joints_in_order_and_revolute(arm):
    plant = arm.plant
    indices = plant.GetJointIndices(arm.model)
    movable = [plant.get_joint(i) for i in indices if plant.get_joint(i).num_positions() > 0]
    assert [j.name() for j in movable] == JOINTS
    assert all(j.type_name() == "revolute" for j in movable)
    assert plant.num_positions(arm.model) == 6
    # The chain: each joint connects consecutive links.
    for k, joint in enumerate(movable):
        assert joint.parent_body().name() == LINK_CHAIN[k]
        assert joint.child_body().name() == LINK_CHAIN[k + 1]
    weld = plant.GetBodyByName("suction_tool", arm.model)
    assert plant.GetBodyByName("gripper_link", arm.model).index() in [
        b.index() for b in plant.GetBodiesWeldedTo(weld)
    ]


def test_actuators(arm):
    plant = arm.plant
    assert plant.num_actuators(arm.model) == 6
    actuators = [plant.get_joint_actuator(JointActuatorIndex(i)) for i in range(6)]
    assert [a.joint().name() for a in actuators] == JOINTS
    for a in actuators:
        assert 0.5 <= a.effort_limit() <= 50.0
    efforts = {a.joint().name(): a.effort_limit() for a in actuators}
    assert efforts["shoulder"] >= 10.0 and efforts["elbow"] >= 10.0


def test_limits(arm):
    for name in JOINTS:
        joint = arm.plant.GetJointByName(name, arm.model)
        lo, hi = LIMITS_DEG[name]
        assert joint.position_lower_limits()[0] == pytest.approx(math.radians(lo), abs=1e-6)
        assert joint.position_upper_limits()[0] == pytest.approx(math.radians(hi), abs=1e-6)
        assert joint.velocity_lower_limits()[0] == pytest.approx(-math.pi, abs=1e-9)
        assert joint.velocity_upper_limits()[0] == pytest.approx(math.pi, abs=1e-9)
        assert joint.default_damping() > 0.0


def test_mass(arm):
    mass = arm.plant.CalcTotalMass(arm.plant_context, [arm.model])
    assert 1.8 <= mass <= 2.5
    tool = arm.plant.GetBodyByName("suction_tool", arm.model).default_mass()
    assert 0.04 <= tool <= 0.09


def test_suction_tip_frame(arm):
    plant = arm.plant
    assert plant.HasFrameNamed("suction_tip", arm.model)
    # The tip z axis is the gripper_link x axis, and the cup ends at the tip plane.
    ctx = arm.plant_context
    plant.SetPositions(ctx, arm.model, np.zeros(6))
    gripper = plant.GetFrameByName("gripper_link", arm.model)
    X_GT = plant.CalcRelativeTransform(ctx, gripper, arm.tip)
    np.testing.assert_allclose(X_GT.rotation().matrix()[:, 2], [1.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(X_GT.translation()[1:], [0.0, 0.0], atol=1e-9)
    assert 0.09 <= X_GT.translation()[0] <= 0.13
    # No geometry of the arm reaches beyond the tip plane at the zero pose (arm along +x).
    query = arm.scene_graph.get_query_output_port().Eval(arm.sg_context)
    inspector = query.inspector()
    tip_x = arm.tip_pose(np.zeros(6)).translation()[0]
    cup = [
        g
        for g in inspector.GetAllGeometryIds()
        if inspector.GetName(g).endswith("cup") and inspector.GetProximityProperties(g)
    ]
    assert len(cup) == 1
    X_WC = query.GetPoseInWorld(cup[0])
    length = inspector.GetShape(cup[0]).length()
    end_x = X_WC.translation()[0] + 0.5 * length * abs(X_WC.rotation().matrix()[0, 2])
    assert end_x == pytest.approx(tip_x, abs=1e-9)


@pytest.mark.parametrize("q", [np.zeros(6), HOME_Q], ids=["zero", "home"])
def test_no_self_collision(arm, q):
    assert arm.close_pairs(q) == []


def test_collision_filters_only_adjacent_links(arm):
    plant = arm.plant
    inspector = arm.scene_graph.model_inspector()
    geometries = {
        name: plant.GetCollisionGeometriesForBody(plant.GetBodyByName(name, arm.model))
        for name in LINK_CHAIN
    }
    assert all(geometries.values())
    for i, a in enumerate(LINK_CHAIN):
        for j in range(i + 1, len(LINK_CHAIN)):
            b = LINK_CHAIN[j]
            filtered = inspector.CollisionFiltered(geometries[a][0], geometries[b][0])
            assert filtered == (j == i + 1), (a, b)


def test_collision_query_detects_self_collision(arm):
    """Sanity check of the query used above: an extreme fold must be reported."""
    q = np.array([0.0, 0.0, math.radians(92.0), 0.0, math.radians(123.0), 0.0])
    assert arm.close_pairs(q), "expected a self-collision in an extreme fold"


def test_efforts_hold_arm_and_payload(arm):
    """Gravity torque of the arm plus a 150 g object at the tip, over the joint range."""
    plant, ctx = arm.plant, arm.plant_context
    limits = np.array(
        [plant.get_joint_actuator(JointActuatorIndex(i)).effort_limit() for i in range(6)]
    )
    payload = np.array([0.0, 0.0, 0.150 * 9.81])  # force the arm must supply, world frame
    rng = np.random.default_rng(0)
    lower, upper = plant.GetPositionLowerLimits(), plant.GetPositionUpperLimits()
    # Arm stretched out horizontally (the worst case for shoulder and elbow), then samples.
    beam_tilt = math.atan2(0.04975, 0.25)
    samples = [np.array([0.0, math.pi / 2 - beam_tilt, beam_tilt - math.pi / 2, 0.0, 0.0, 0.0])]
    samples += list(rng.uniform(lower, upper, size=(300, 6)))
    worst = np.zeros(6)
    for q in samples:
        plant.SetPositions(ctx, arm.model, q)
        J = plant.CalcJacobianTranslationalVelocity(
            ctx,
            JacobianWrtVariable.kQDot,
            arm.tip,
            np.zeros(3),
            plant.world_frame(),
            plant.world_frame(),
        )
        tau = -plant.CalcGravityGeneralizedForces(ctx) + J.T @ payload
        worst = np.maximum(worst, np.abs(tau))
    assert np.all(worst <= 0.5 * limits), (worst, limits)


def _grid():
    for z in (0.02, 0.12):
        for x in np.linspace(0.20, 0.40, 5):
            for y in np.linspace(-0.14, 0.14, 5):
                yield np.array([x, y, z])


def test_reach_grid_pointing_down(arm):
    unreachable = []
    previous = None
    for p in _grid():
        yaw = math.atan2(p[1], p[0])
        guesses = [
            [yaw, 0.3, 0.3, 0.0, 1.0, 0.0],
            [yaw, -0.3, 0.8, 0.0, 1.1, 0.0],
            [yaw, 0.6, -0.2, 0.0, 1.2, 0.0],
        ]
        if previous is not None:
            guesses.insert(0, previous)
        q = arm.solve_ik(p, guesses)
        if q is None:
            unreachable.append(tuple(np.round(p, 3)))
            continue
        previous = q
        X_WT = arm.tip_pose(q)
        assert np.all(np.abs(X_WT.translation() - p) <= POS_TOL + SOLVER_SLACK)
        z_axis = X_WT.rotation().matrix()[:, 2]
        assert math.acos(np.clip(-z_axis[2], -1.0, 1.0)) <= ANGLE_TOL + SOLVER_SLACK
    assert unreachable == [], f"unreachable grid points: {unreachable}"


def test_far_point_unreachable(arm):
    guesses = [[0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.5, -1.0, 0.0, 0.0, 0.0]]
    assert arm.solve_ik(np.array([1.0, 0.0, 0.1]), guesses, point_down=False) is None
    assert arm.solve_ik(np.array([1.0, 0.0, 0.1]), guesses, point_down=True) is None
