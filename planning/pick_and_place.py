"""The pick-and-place supervisor: a state machine that clears the tote by suction.

capture -> select -> approach -> descend (until seal or the depth limit) ->
seal_wait -> lift -> carry -> release -> capture ... until the tote is empty,
nothing is pickable, or a task limit is hit. Each attempt is logged with its
outcome: ``success``, ``no_candidate``, ``unreachable``, ``no_seal``,
``dropped`` or ``missed_drop_bin``.

The capture of the next pick is hidden behind the carry: as soon as the arm
and the held object are out of the camera's view (:class:`CameraView`), the
next frame is taken and the next pick planned from the drop pose, so after the
release the arm goes straight on to the next pre-grasp; the delivery is judged
once the object has come to rest (at the earliest ``release_wait_s`` after the
release), while the arm is on its way: one that bounced out of the drop bin is
``missed_drop_bin``. Each attempt records the simulated time of its phases
(``phases_s``) and the wall time of its detection and plans. Moves
through via points are one smooth Toppra-timed trajectory each
(:func:`plan_smooth_move`), or with ``move_planner: kto`` one optimised by
Drake's KinematicTrajectoryOptimization (:func:`plan_optimised_move`), checked
for collisions (the carry with the held object on the cup) and falling back to
the Toppra move and then to stopping at the via points. With ``smooth_moves``
(and Toppra moves) the lift flows into the carry without stopping: straight up
until the held object is clear of the tote and the clutter, then one
Toppra-timed turn onto the direct carry, checked for collisions with the held
object (:meth:`PickAndPlaceSupervisor._plan_lift_into_carry`); the vacuum vents
during the carry's last _VENT_LEAD_S, so that the object lets go as the arm
arrives. A carry that collides low and higher goes over the top
(:meth:`PickAndPlaceSupervisor._carry_over_the_top`), to the drop spot over the
lowest pile (:meth:`PickAndPlaceSupervisor._next_drop_spot`).
"""

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import Frame, ModelInstanceIndex, RigidBody
from pydrake.systems.framework import Context, LeafSystem, State
from pydrake.trajectories import PiecewisePolynomial, Trajectory

from perception.candidates import SuctionCandidate
from planning.camera_view import CameraView, body_boxes, box_corners
from planning.ik import IkOptions, SuctionIk
from planning.regions import BinRegion
from planning.trajectory import (
    Attached,
    JointLimits,
    SmoothMove,
    first_collision,
    plan_joint_move,
    plan_optimised_move,
    plan_path_into_line,
    plan_smooth_move,
    plan_straight_line,
    plan_straight_path,
    retime_path,
    slerp_axis,
)

_DOWN = np.array([0.0, 0.0, -1.0])
# Where the planning model keeps the object being carried away while it plans the next pick.
_PARKED = RigidTransform([5.0, 5.0, -5.0])
# How much higher than the lift's end a carry goes when the direct one would hit something (m).
_HIGHER_CARRY_M = 0.08
# Shorter lifts tried, as fractions of lift_height_m, when the full one is out of reach.
_SHORT_LIFTS = (1.0, 0.6, 0.3)
# Where the full lift is out of reach, the highest one is found to within this (m).
_LIFT_SEARCH_M = 0.01
# The attempt's phases by supervisor mode (simulated time spent in each, per attempt).
_PHASES = {"approach": "approach", "descend": "descend", "seal_wait": "seal", "lift": "lift",
           "carry": "carry", "release": "release", "retreat": "return"}
# A held object counts as on the cup when its surface is this close to the tip (m).
_ON_CUP_M = 0.02
# The lift flows into the carry (smooth_moves) only once the held object's lowest point
# (and the cup) is this far above the tote's rim and every other object in the tote (m):
# the lift is a straight line until then.
_BLEND_CLEARANCE_M = 0.02
# Where the lift's turn joins the straight joint line from the lift's end to the drop
# pose (the fraction of it cut short), tried in turn until one is clear of collisions:
# the further along, the faster (on a cylinder lifted from the tote centre, lift then
# carry 1.49 s; blended, joining at 0.05 1.48 s, 0.4 1.45 s, 0.8 1.33 s, 0.97 1.33 s).
_BLEND_JOINS = (0.8, 0.4)
# A cup still tilted at the lift's end turns upright on the way instead of stopping to:
# the turn joins the line from the upright pose early, so the swing is upright.
_BLEND_JOINS_UPRIGHT = (0.3, 0.15)
# Toppra grid points along a blended lift and carry (one move, longer than a lift).
_BLEND_GRID = 50
# Collision-check samples of a blended path: one per this much joint motion (rad).
_BLEND_SAMPLE_RAD = 0.03
# The vacuum is turned off this long before the carry ends, so that the cup vents while
# the arm comes to rest over the drop bin: at the cup's 0.03 s decay time 19% of the
# pull (3.5 N of 18.8) is left on arrival, more than the heaviest cylinder (150 g) needs
# against gravity and the arm's deceleration (2 N); the object lets go after arrival.
_VENT_LEAD_S = 0.05
# A drop spot's pile: the objects in the drop bin whose origin is within this (m) of it,
# horizontally; piles within _PILE_TIE_M of the lowest count as equal.
_PILE_RADIUS_M = 0.07
_PILE_TIE_M = 0.01
# How far the tip is raised out of a contact a move starts in (m), first straight up,
# then up and back toward the base.
_RAISE_DISTANCES_M = (0.04, 0.08, 0.12)
# Shifts (m) of the over-the-top carry's first corner toward the arm's base and the drop
# pose, tried when the arm cannot rise high enough over the lift's end.
_OVER_SHIFTS_M = (0.04, 0.08)
# An object counts as not moved since a no-seal while within this (m) of where it was.
_MOVED_M = 0.01


def _add_wall(attempt: dict, what: str, seconds: float) -> dict:
    """The attempt with ``seconds`` of wall time added to its ``<what>_wall_s``."""
    key = f"{what}_wall_s"
    return {**attempt, key: round(attempt.get(key, 0.0) + seconds, 5)}


def _tilt_deg(z_W: np.ndarray) -> float:
    """The angle of a cup direction from straight down (deg)."""
    return _angle_deg(z_W, _DOWN)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """The angle between two unit vectors (deg)."""
    return math.degrees(math.acos(min(max(float(np.asarray(a) @ np.asarray(b)), -1.0), 1.0)))


def lengthened_line(line: Callable[[float], PiecewisePolynomial | None],
                    path: PiecewisePolynomial, *, short_m: float, long_m: float,
                    tolerance_m: float = _LIFT_SEARCH_M) -> tuple[PiecewisePolynomial, float]:
    """The longest straight line that works, and its length: ``path`` is ``line(short_m)``,
    which works, and ``line(long_m)`` does not; bisection between them, to tolerance_m.
    ``line(length)`` returns the path of that length or None where it fails."""
    while long_m - short_m > tolerance_m:
        middle = 0.5 * (short_m + long_m)
        longer = line(middle)
        if longer is None:
            long_m = middle
        else:
            short_m, path = middle, longer
    return path, short_m


@dataclass
class PlannerConfig:
    """How the supervisor plans each pick (lengths in m, times in s)."""

    # "vertical" (the paper's), "normal" (along the surface normal) or "auto"
    # (vertical unless the surface tilts more than vertical_cone_deg).
    approach: str = "vertical"
    vertical_cone_deg: float = 10.0
    # Steepest approach off vertical ("normal" and "auto"); the camera sources offer no
    # face that leans further.
    max_tilt_deg: float = 50.0
    # When a tilted approach along the normal is out of reach, the cup may lean this
    # much off the normal toward vertical (below the cup's max_seal_angle_deg); 0: never.
    fallback_lean_deg: float = 15.0
    pregrasp_standoff_m: float = 0.06  # pre-grasp distance back along the approach axis
    descend_overshoot_m: float = 0.008  # depth limit: how far past the surface to push
    # After the seal, the descent goes on until the object rests this close to the cup
    # face (the pull fades to nothing at the seal distance, so a seal at the edge of
    # range would not hold the object).
    seated_gap_m: float = 0.001
    # Where the cup meets the face further than this off its normal (a fallback lean),
    # the descent stops at the first seal and eases back askew_ease_off_m along its line,
    # so that the pull draws the face onto the cup: pressing on along a slanted axis
    # tips the object away until the seal breaks, and holding still leaves the lip
    # pressed on one side, the face askew and short of the cup.
    press_on_within_deg: float = 12.0
    # How far such a seal eases back along the descent (about the cup radius x tan of
    # the lean: the near side of the lip comes clear of the face); 0: it holds still.
    askew_ease_off_m: float = 0.003
    # Such a seal lifts once its face is this close: the lip touches on one side
    # before the centre comes in (a 15-degree lean holds it 1-2 mm off), and the
    # lift draws it home, where the pull is still over half the full one.
    askew_seated_gap_m: float = 0.002
    lift_height_m: float = 0.10  # straight lift before carrying
    # "up" (straight up, then along the cup axis if that is blocked) or "axis"
    # (back out along the cup axis first).
    lift_direction: str = "up"
    # The lift goes on until the tip is this high above the tote's rim, so that a
    # long object hanging from the cup clears the wall when carried.
    carry_clearance_m: float = 0.16
    drop_height_m: float = 0.15  # tip height above the drop bin's rim at release
    # Releases go to this many spots over the drop bin (1: over its centre), on an
    # ellipse at drop_spread of the bin's inner half sizes, so that an object does not
    # land on the one delivered before it: the spot over the lowest pile, in turn
    # among equal piles.
    drop_spots: int = 4
    drop_spread: float = 0.5
    suppress_radius_m: float = 0.03  # candidates this close to a failed point are skipped
    # An object that failed to seal this many times, and has not moved since, is passed
    # over (a side too thin or tilted for the cup, however the detector rates it); 0:
    # never.
    max_no_seals_per_object: int = 2
    seal_wait_s: float = 0.08  # after the seal, before lifting (vacuum builds)
    no_seal_wait_s: float = 0.15  # at the depth limit, how long to wait for a seal
    recapture_wait_s: float = 0.5  # after a capture that found nothing to pick
    release_wait_s: float = 0.35  # after vacuum off, the earliest the drop is judged
    # The drop is judged once the delivered object has come to rest (slower than
    # rest_speed_m_s for rest_hold_s), or rest_timeout_s after vacuum off where it is
    # by then; an object that bounced out of the drop bin is a failed delivery.
    rest_speed_m_s: float = 0.02
    rest_hold_s: float = 0.05
    rest_timeout_s: float = 3.0
    # With the next pick planned during the carry, the arm leaves this long after
    # vacuum off (once the seal is gone); the drop is still judged at rest, as below.
    let_go_s: float = 0.1
    # Capture the next frame during the carry once the arm is out of the camera's view
    # (needs the supervisor's camera); otherwise after the release, at the drop pose.
    capture_during_carry: bool = True
    view_margin_m: float = 0.01  # added to the arm's bounding boxes (tracking lag)
    # Timing of the straight lift lines: "toppra", "trapezoid" or "fastest" (both, the
    # shorter kept; costs the trapezoid's time on top).
    line_retime: str = "toppra"
    # The same for the descend into the clutter (oracle, seeds 0-9: Toppra 0.880 attempt
    # success, the trapezoid 0.838; both within the noise of 10 episodes).
    descend_retime: str = "toppra"
    # Moves through via points without stopping (Toppra); False: stop at each via.
    smooth_moves: bool = True
    # The lift flows into the carry without stopping once the held object is clear of
    # the tote and the clutter (with smooth_moves and the toppra move planner); False:
    # lift, stop, then carry.
    lift_into_carry: bool = True
    # Planner of the moves through free space (carry, return to the next pre-grasp):
    # "toppra" (a C2 spline through the via points, Toppra-timed) or "kto" (Drake's
    # KinematicTrajectoryOptimization: a B-spline minimising duration and path length
    # under the joint limits, then Toppra-retimed; on cylinders it plans slower and
    # moves no faster, so it is not the default). Either is checked for collisions
    # with the held object; a KTO plan that fails, collides or overruns
    # kto_time_budget_s gives way to the Toppra move (counted in planner_fallbacks).
    move_planner: str = "toppra"
    kto_time_budget_s: float = 0.1  # wall time per KTO solve (s); past it, the Toppra move
    kto_max_iterations: int = 100  # SNOPT major iterations per KTO solve
    kto_control_points: int = 10  # B-spline control points of a KTO move
    max_candidates_tried: int = 6  # per capture, best first
    update_period_s: float = 0.01
    velocity_limit: float = math.pi  # rad/s, every joint
    acceleration_limit: float = 8.0  # rad/s^2, every joint
    # The carry first turns the cup to point down above the tote (so a held object
    # hangs below the cup rather than peeling off its side), then moves to the drop bin.
    upright_before_carry: bool = True
    ik: IkOptions = field(default_factory=IkOptions)


class UnreachableDropSpot(ValueError):
    """A release spot over the drop bin that the arm cannot reach with the cup down."""


@dataclass
class TaskConfig:
    """When the supervisor stops."""

    max_attempts: int = 30
    max_time_s: float = 120.0  # simulated time after the task starts
    max_consecutive_failures: int = 5


@dataclass(frozen=True)
class _Plan:
    """The supervisor's abstract state: immutable, replaced at each update."""

    mode: str = "wait"
    trajectory: Trajectory | None = None
    t0: float = 0.0
    vacuum: float = 0.0
    target_body: int | None = None
    target: SuctionCandidate | None = None
    lost: bool = False
    attempt: dict | None = None
    attempts: tuple = ()
    failed_points: tuple = ()
    no_seals: tuple = ()  # (body index, its position then) of each no-seal
    consecutive_failures: int = 0
    done_reason: str | None = None
    prepared: dict | None = None  # the next pick, captured and planned during the carry
    prepare_tried: bool = False  # this carry already tried to prepare one
    pending: dict | None = None  # a delivery let go of, judged at rest after its judge_s
    watch: dict | None = None  # the released object's last position, to tell it is at rest
    planning_times: tuple = ()  # wall time of each plan (s)
    detection_times: tuple = ()  # wall time of each candidates evaluation (s)
    fallbacks: int = 0  # smooth moves whose optimisation failed (stopping moves instead)
    carries: int = 0  # carries planned so far
    drop_spot: int = 0  # the drop spot of the last carry planned (see _next_drop_spot)
    # A lift blended into its carry: the lift turns into the carry this long into the
    # trajectory (the carry's start), on the same trajectory (None: the carry is planned
    # when the lift ends).
    carry_at: float | None = None
    phase_t0: float | None = None  # when the current phase began, if not at t0

    def __deepcopy__(self, memo: dict) -> "_Plan":
        return self  # Immutable; Drake copies state often.


class PickAndPlaceSupervisor(LeafSystem):
    """Plans and sequences suction picks from the tote into the drop bin.

    .. pydrake_system::

        name: PickAndPlaceSupervisor
        input_ports:
        - robot_state
        - candidates
        - suction_state
        - body_poses
        output_ports:
        - desired_state
        - vacuum_command

    ``candidates`` is a list of :class:`SuctionCandidate` (world frame), read
    only at capture, so a camera and detector upstream run once per attempt.
    ``suction_state`` needs ``sealed`` and ``body_index`` attributes.
    ``body_poses`` (the plant's) keep the planning model's objects current and
    tell whether an object reached the drop bin.

    ``planning_context`` is a context of ``plant`` (its own, not the
    simulator's) whose geometry query input is connected, e.g. from
    ``diagram.CreateDefaultContext()`` of a diagram holding the plant and its
    SceneGraph: the supervisor moves its robot and objects to plan.

    ``camera`` (the view of the camera that feeds ``candidates``) lets the next
    capture happen during the carry, once no moving link of the arm nor the
    held object is in view; without it the capture waits for the release.

    Records (attempts, planning and detection times, fallbacks) live in the
    Context's abstract state; their accessors take this system's context or
    the root context of a diagram holding it.
    """

    def __init__(self, plant: MultibodyPlant, *, planning_context: Context,
                 robot: ModelInstanceIndex, tip_frame: Frame,
                 object_bodies: Sequence[RigidBody], tote: BinRegion, drop_bin: BinRegion,
                 home_q: np.ndarray, start_time_s: float, config: PlannerConfig | None = None,
                 task: TaskConfig | None = None, camera: CameraView | None = None):
        super().__init__()
        for key in ("line_retime", "descend_retime"):
            value = getattr(config or PlannerConfig(), key)
            if value not in ("toppra", "trapezoid", "fastest"):
                raise ValueError(f"PlannerConfig.{key}: expected toppra, trapezoid or "
                                 f"fastest, got {value!r}")
        if (config or PlannerConfig()).move_planner not in ("toppra", "kto"):
            raise ValueError(f"PlannerConfig.move_planner: expected toppra or kto, got "
                             f"{(config or PlannerConfig()).move_planner!r}")
        self._camera = camera
        self._plant = plant
        self._robot = robot
        self._tip_frame = tip_frame
        self._config = config or PlannerConfig()
        self._task = task or TaskConfig()
        self._tote, self._drop_bin = tote, drop_bin
        self._start = float(start_time_s)
        self._home_q = np.asarray(home_q, dtype=float)
        self._objects = {int(body.index()): body for body in object_bodies}
        self._nq = plant.num_positions(robot)
        self._limits = JointLimits(
            velocity=np.full(self._nq, self._config.velocity_limit),
            acceleration=np.full(self._nq, self._config.acceleration_limit))
        self._planning_context = planning_context
        self._ik = SuctionIk(plant, robot=robot, tip_frame=tip_frame, nominal_q=self._home_q,
                             options=self._config.ik)
        self._drop_qs = self._solve_drop_poses()
        self._boxes_cache: dict[int, list] = {}
        fixed = {int(b.index()) for b in plant.GetBodiesWeldedTo(plant.world_body())}
        self._arm_boxes = [
            (body, boxes) for body in (plant.get_body(i) for i in plant.GetBodyIndices(robot))
            if int(body.index()) not in fixed and (boxes := self._body_boxes(body))]

        self._robot_state = self.DeclareVectorInputPort("robot_state", 2 * self._nq)
        self._candidates = self.DeclareAbstractInputPort("candidates", AbstractValue.Make([]))
        self._suction = self.DeclareAbstractInputPort("suction_state", AbstractValue.Make(None))
        self._poses = self.DeclareAbstractInputPort("body_poses",
                                                    AbstractValue.Make([RigidTransform()]))
        hold = PiecewisePolynomial(self._home_q.reshape(-1, 1))
        self._plan_index = self.DeclareAbstractState(AbstractValue.Make(
            _Plan(trajectory=hold)))
        self.DeclarePeriodicUnrestrictedUpdateEvent(self._config.update_period_s, 0.0,
                                                    self._update)
        self.DeclareForcedUnrestrictedUpdateEvent(self._update)  # For tests.
        self.DeclareVectorOutputPort("desired_state", 2 * self._nq, self._calc_desired_state,
                                     prerequisites_of_calc={self.all_state_ticket(),
                                                            self.time_ticket()})
        self.DeclareVectorOutputPort("vacuum_command", 1, self._calc_vacuum,
                                     prerequisites_of_calc={self.all_state_ticket()})

    # ---- Ports and results --------------------------------------------------

    def robot_state_input_port(self):
        return self._robot_state

    def candidates_input_port(self):
        return self._candidates

    def suction_state_input_port(self):
        return self._suction

    def body_poses_input_port(self):
        return self._poses

    def desired_state_output_port(self):
        return self.GetOutputPort("desired_state")

    def vacuum_command_output_port(self):
        return self.GetOutputPort("vacuum_command")

    def drop_q(self, spot: int = 0) -> np.ndarray:
        """The joint pose over the given drop spot (counted from 0, modulo the spots);
        also a pose clear of the camera's view."""
        return self._drop_qs[spot % len(self._drop_qs)].copy()

    def _next_drop_spot(self, context: Context, plan: _Plan, *, held: int | None) -> int:
        """The drop spot for the next carry: the one over the lowest pile in the drop
        bin (the highest object within _PILE_RADIUS_M of the spot, in the planning
        model), taking the spots in turn (from carries % count) among equal piles."""
        count = len(self._drop_qs)
        order = [(plan.carries + k) % count for k in range(count)]
        if count == 1:
            return order[0]
        self._sync_planning_context(context, self._poses.Eval(context))
        floor = self._drop_bin.point_above_centre(0.0)[2]
        piles = {spot: floor for spot in order}
        for p_WB, top in self._object_tops(self._drop_bin, held=held):
            for spot in order:
                if np.linalg.norm(p_WB[:2] - self._drop_points[spot][:2]) <= _PILE_RADIUS_M:
                    piles[spot] = max(piles[spot], top)
        lowest = min(piles.values())
        return next(spot for spot in order if piles[spot] <= lowest + _PILE_TIE_M)

    def attempts(self, context: Context) -> list[dict]:
        """Every attempt so far: start and end time, target, object, outcome.

        ``end_s`` is when the arm was done with it (after a release planned
        ahead, when it left for the next pick); the delivery is judged
        once the object is at rest, at the earliest ``release_wait_s`` after the
        release (``judged_s``). ``phases_s``: simulated time in each phase
        (approach, descend, seal, lift, carry, release); ``detect_wall_s`` and
        ``plan_wall_s``: wall time of its detection and of all its plans;
        ``captured_during_carry``: whether it was captured and planned during the
        previous carry.
        """
        return [dict(a) for a in self._plan(self._own(context)).attempts]

    def status(self, context: Context) -> tuple[str, str | None]:
        """The current mode and, once finished, why it stopped."""
        plan = self._plan(self._own(context))
        return plan.mode, plan.done_reason

    def planning_times_s(self, context: Context) -> list[float]:
        """Wall time of each plan so far (s): each capture's pick, each lift, each carry.

        ``context``: this system's context, or the root context of its diagram.
        """
        return list(self._plan(self._own(context)).planning_times)

    def detection_times_s(self, context: Context) -> list[float]:
        """Wall time of each evaluation of the candidates input so far (s).

        ``context``: this system's context, or the root context of its diagram.
        """
        return list(self._plan(self._own(context)).detection_times)

    def planner_fallbacks(self, context: Context) -> int:
        """How many smooth moves fell back to stopping at their via points."""
        return self._plan(self._own(context)).fallbacks

    def _own(self, context: Context) -> Context:
        """This system's context, given its own or the root context of its diagram."""
        try:
            self.ValidateContext(context)
            return context
        except RuntimeError:
            return self.GetMyContextFromRoot(context)

    # ---- Outputs -------------------------------------------------------------

    def _plan(self, context: Context) -> _Plan:
        return context.get_abstract_state(self._plan_index).get_value()

    def _calc_desired_state(self, context: Context, output) -> None:
        plan = self._plan(context)
        t = context.get_time() - plan.t0
        trajectory = plan.trajectory
        t = min(max(t, trajectory.start_time()), trajectory.end_time())
        q = trajectory.value(t).ravel()
        v = (trajectory.EvalDerivative(t, 1).ravel() if trajectory.end_time() > 0
             else np.zeros(self._nq))
        output.SetFromVector(np.concatenate([q, v]))

    def _calc_vacuum(self, context: Context, output) -> None:
        output.SetAtIndex(0, self._plan(context).vacuum)

    # ---- The state machine ---------------------------------------------------

    def _update(self, context: Context, state: State) -> None:
        plan = self._plan(context)
        t = context.get_time()
        new_plan = self._step(context, plan, t)
        if new_plan is not plan:
            state.get_mutable_abstract_state(self._plan_index).set_value(new_plan)

    def _step(self, context: Context, plan: _Plan, t: float) -> _Plan:
        config = self._config
        if plan.pending is not None:
            plan = self._track_pending(context, plan, t)
        elapsed = t - plan.t0
        finished = plan.trajectory is not None and elapsed >= plan.trajectory.end_time()
        if plan.mode == "done":
            return plan
        if plan.mode == "finishing":  # Done once the last delivery is judged.
            return plan if plan.pending is not None else dataclasses.replace(plan, mode="done")
        if plan.mode == "wait":
            if t < self._start:
                return plan
            return dataclasses.replace(plan, mode="capture")
        if plan.mode == "capture":
            if plan.trajectory is not None and plan.attempt is None and elapsed < 0:
                return plan
            return self._capture(context, plan, t)
        sealed_on = self._sealed_body(context)
        if plan.mode == "approach" and finished:
            return self._begin(plan, t, mode="descend", trajectory=plan.attempt["_descend"],
                               vacuum=1.0)
        if plan.mode == "descend":
            if sealed_on is not None and (finished or self._seated(context, plan)
                                          or self._askew(plan)):
                if self._askew(plan) and not self._seated(context, plan):
                    hold = self._eased_off(plan, t)
                else:
                    hold = self._hold(plan, t)
                return self._begin(plan, t, mode="seal_wait", trajectory=hold,
                                   target_body=sealed_on)
            if elapsed >= plan.trajectory.end_time() + config.no_seal_wait_s:
                return self._retreat(context, plan, t, outcome="no_seal")
            return plan
        if plan.mode == "seal_wait" and elapsed >= config.seal_wait_s:
            if sealed_on is None or not self._seated(context, plan):
                # Sealed at the edge of range and the object has not come to the cup.
                if elapsed < config.seal_wait_s + config.no_seal_wait_s:
                    return plan
                return self._retreat(context, plan, t, outcome="no_seal")
            start = time.perf_counter()
            lift = self._plan_lift(context, plan, t)
            if lift is None:  # Let go where it is, and back away.
                plan = self._timed(plan, start)
                return self._retreat(context, plan, t, outcome="unreachable")
            spot = self._next_drop_spot(context, plan, held=sealed_on)
            blended = self._plan_lift_into_carry(context, lift, held=sealed_on, spot=spot)
            if blended is None:  # The carry is planned once the lift has stopped.
                lift = retime_path(lift, self._limits, method=config.line_retime)
                plan = self._timed(plan, start)
                return self._begin(plan, t, mode="lift", trajectory=lift)
            trajectory, carry_at = blended
            plan = self._begin(self._timed(plan, start), t, mode="lift",
                               trajectory=trajectory, carry_at=carry_at,
                               carries=plan.carries + 1, drop_spot=spot)
            return dataclasses.replace(plan, attempt=dict(plan.attempt or {},
                                                          lift_into_carry=True))
        if (plan.mode in ("lift", "carry") and sealed_on is None and not plan.lost
                and plan.vacuum > 0.0):  # (Not once it is venting over the drop bin.)
            # Where the seal was lost, for the attempt log.
            in_phase = t - (plan.t0 if plan.phase_t0 is None else plan.phase_t0)
            attempt = dict(plan.attempt or {}, seal_lost_in=plan.mode,
                           seal_lost_after_s=round(in_phase, 3))
            plan = dataclasses.replace(plan, lost=True, attempt=attempt)
        if plan.mode == "lift" and plan.carry_at is not None:
            if elapsed < plan.carry_at - 1e-9:
                return plan
            # The carry (already planned, blended into the lift) starts: the same trajectory.
            plan = self._close_phase(plan, t)
            return dataclasses.replace(plan, mode="carry", phase_t0=t, carry_at=None,
                                       prepared=None, prepare_tried=False)
        if plan.mode == "lift" and finished:
            start = time.perf_counter()
            held = None if plan.lost else plan.target_body
            spot = self._next_drop_spot(context, plan, held=held)
            carry = self._plan_carry(context, self._hold_q(plan, t), held=held, spot=spot)
            plan = self._timed(plan, start, move=carry)
            return self._begin(plan, t, mode="carry", trajectory=carry.trajectory,
                               prepared=None, prepare_tried=False, carries=plan.carries + 1,
                               drop_spot=spot)
        if plan.mode == "carry":
            if not plan.prepare_tried and self._may_capture_now(context, plan, finished):
                plan = self._prepare_next(context, plan, t)
            if finished:
                return self._begin(plan, t, mode="release", trajectory=self._hold(plan, t),
                                   vacuum=0.0)
            if plan.vacuum > 0.0 and elapsed >= plan.trajectory.end_time() - _VENT_LEAD_S:
                return dataclasses.replace(plan, vacuum=0.0)  # Vent while arriving.
            return plan
        if plan.mode == "release":
            if (plan.prepared is not None and elapsed >= config.let_go_s and sealed_on is None
                    and self._may_leave_early(plan, t)):
                return self._leave_for_prepared(context, plan, t)
            if elapsed >= config.release_wait_s and sealed_on is None:
                if self._may_leave_early(plan, t):  # Capture now; judge it at rest.
                    plan = self._pend(context, plan, t)
                    return dataclasses.replace(plan, mode="capture", attempt=None, lost=False,
                                               target=None, prepared=None)
                watch = self._observe(context, plan.watch, plan.target_body, t)
                if self._rested(watch, t):
                    outcome = self._judge_delivery(context, plan.target_body, lost=plan.lost)
                    return self._finish_attempt(plan, t, outcome=outcome, mode="capture")
                return dataclasses.replace(plan, watch=watch)
            if elapsed >= config.rest_timeout_s:
                outcome = self._judge_delivery(context, plan.target_body, lost=plan.lost)
                return self._finish_attempt(plan, t, outcome=outcome, mode="capture")
            return plan
        if plan.mode == "retreat" and finished:
            return dataclasses.replace(plan, mode="capture")
        return plan

    def _timed(self, plan: _Plan, start: float, *, move: SmoothMove | None = None,
               own: bool = True) -> _Plan:
        """The plan with the wall time since ``start`` recorded (and a fallback counted);
        with ``own`` also added to the current attempt's ``plan_wall_s``."""
        fallback = int(move is not None and move.method == "fallback")
        spent = time.perf_counter() - start
        plan = dataclasses.replace(plan, planning_times=plan.planning_times + (spent,),
                                   fallbacks=plan.fallbacks + fallback)
        if own and plan.attempt is not None:
            plan = dataclasses.replace(plan, attempt=_add_wall(plan.attempt, "plan", spent))
        return plan

    def _begin(self, plan: _Plan, t: float, *, mode: str, trajectory: Trajectory,
               **changes) -> _Plan:
        plan = self._close_phase(plan, t)
        changes = {"carry_at": None, "phase_t0": None, **changes}
        return dataclasses.replace(plan, mode=mode, trajectory=trajectory, t0=t, **changes)

    def _close_phase(self, plan: _Plan, t: float) -> _Plan:
        """The plan with the (simulated) time spent in the current mode added to its
        attempt's ``phases_s`` (approach, descend, seal, lift, carry, release, return)."""
        phase = _PHASES.get(plan.mode)
        if plan.attempt is None or phase is None:
            return plan
        phases = dict(plan.attempt.get("phases_s", {}))
        began = plan.t0 if plan.phase_t0 is None else plan.phase_t0
        phases[phase] = round(phases.get(phase, 0.0) + max(t - max(began, 0.0), 0.0), 4)
        return dataclasses.replace(plan, attempt={**plan.attempt, "phases_s": phases})

    def _hold_q(self, plan: _Plan, t: float) -> np.ndarray:
        trajectory = plan.trajectory
        s = min(max(t - plan.t0, trajectory.start_time()), trajectory.end_time())
        return trajectory.value(s).ravel()

    def _hold(self, plan: _Plan, t: float) -> PiecewisePolynomial:
        return PiecewisePolynomial(self._hold_q(plan, t).reshape(-1, 1))

    # ---- Capture and select ----------------------------------------------------

    def _capture(self, context: Context, plan: _Plan, t: float) -> _Plan:
        task = self._task
        if len(plan.attempts) >= task.max_attempts:
            return self._done(plan, t, "max_attempts")
        if t - self._start >= task.max_time_s:
            return self._done(plan, t, "max_time")
        if plan.consecutive_failures >= task.max_consecutive_failures:
            return self._done(plan, t, "nothing_pickable")
        poses = self._poses.Eval(context)
        if not any(self._tote.contains(poses[i].translation()) for i in self._objects):
            return self._done(plan, t, "tote_empty")

        plan, candidates, usable = self._detect(context, plan)
        attempt = _add_wall({"start_s": round(t, 4), "candidates": len(candidates),
                             "captured_during_carry": False}, "detect",
                            plan.detection_times[-1])
        if not usable:
            return self._fail_at_capture(plan, t, attempt, "no_candidate", points=[])
        start = time.perf_counter()
        self._sync_planning_context(context, poses)
        refusals: list[list[str]] = []
        picked = self._select(usable, self._hold_q(plan, t), refusals=refusals)
        plan = self._timed(plan, start, move=picked[1] if picked else None, own=False)
        attempt = _add_wall(attempt, "plan", plan.planning_times[-1])
        if picked is not None:
            candidate, approach, descend, body = picked
            attempt.update(self._target_record(candidate, descend, body))
            return self._begin(plan, t, mode="approach", trajectory=approach.trajectory,
                               vacuum=0.0, target=candidate, target_body=body, lost=False,
                               attempt=attempt, prepared=None)
        tried = [c.p_W for c in usable[:self._config.max_candidates_tried]]
        attempt["refused"] = [{"p_W": [round(float(x), 4) for x in c.p_W],
                               "score": round(float(c.score), 4), "why": why}
                              for c, why in zip(usable[:len(refusals)], refusals, strict=True)]
        return self._fail_at_capture(plan, t, attempt, "unreachable", points=tried)

    def _detect(self, context: Context, plan: _Plan, *, also_suppress: tuple = ()):
        """(plan with the detection time recorded, all candidates, the usable ones:
        in the tote, away from failed points and ``also_suppress``)."""
        start = time.perf_counter()
        candidates: list[SuctionCandidate] = list(self._candidates.Eval(context))
        plan = dataclasses.replace(
            plan, detection_times=plan.detection_times + (time.perf_counter() - start,))
        suppressed = dataclasses.replace(plan, failed_points=plan.failed_points + also_suppress)
        usable = [c for c in candidates if self._tote.contains(c.p_W, margin=0.01)
                  and not self._suppressed(suppressed, c.p_W)]
        passed_over = self._passed_over(context, plan)
        if passed_over:
            usable = [c for c in usable if self._body_at(c.p_W) not in passed_over]
        return plan, candidates, usable

    def _passed_over(self, context: Context, plan: _Plan) -> set[int]:
        """The objects that failed to seal max_no_seals_per_object times and have not
        moved (_MOVED_M) since; the planning model synced to the measured poses when
        there are any."""
        limit = self._config.max_no_seals_per_object
        if limit <= 0 or len(plan.no_seals) < limit:
            return set()
        poses = self._poses.Eval(context)
        counts: dict[int, int] = {}
        for body, p_W in plan.no_seals:
            if np.linalg.norm(poses[body].translation() - p_W) <= _MOVED_M:
                counts[body] = counts.get(body, 0) + 1
        passed = {body for body, count in counts.items() if count >= limit}
        if passed:
            self._sync_planning_context(context, poses)
        return passed

    def _select(self, usable: list[SuctionCandidate], q_now: np.ndarray, *,
                refusals: list[list[str]] | None = None):
        """(candidate, approach, descend, body) of the first usable candidate with a
        plan from q_now, or None. ``refusals`` gets, per candidate tried and refused, why
        each of its approach axes failed."""
        for candidate in usable[:self._config.max_candidates_tried]:
            why: list[str] = []
            picked = self._plan_pick(candidate, q_now, refusals=why)
            if picked is not None:
                return (candidate, *picked)
            if refusals is not None:
                refusals.append(why)
        return None

    def _target_record(self, candidate: SuctionCandidate, descend: Trajectory,
                       body: int | None) -> dict:
        record = {"target_p_W": [round(float(x), 4) for x in candidate.p_W],
                  "target_n_W": [round(float(x), 4) for x in candidate.n_W],
                  "score": round(candidate.score, 4), "_descend": descend,
                  "object": self._objects[body].name() if body in self._objects else None}
        # The cup's axis at the end of the descent: how far it points off straight down,
        # and off the face's normal (a fallback lean, or the vertical cone).
        z_W = self._tip_pose(descend.value(descend.end_time()).ravel()).rotation().matrix()[:, 2]
        record["cup_tilt_deg"] = round(_tilt_deg(z_W), 2)
        record["cup_off_normal_deg"] = round(_angle_deg(z_W, -candidate.n_W), 2)
        if candidate.pixel is not None:
            record["pixel"] = [int(candidate.pixel[0]), int(candidate.pixel[1])]
        return record

    # ---- The next pick, planned during the carry ----------------------------------

    def _may_capture_now(self, context: Context, plan: _Plan, finished: bool) -> bool:
        """Whether the next frame may be taken now: during the carry, once the arm and
        the held object are out of the camera's view (without a camera: at the drop
        pose, where the capture after the release would have been taken)."""
        if not self._config.capture_during_carry:
            return False
        if self._camera is None:
            return finished
        return not self._arm_in_view(context, plan)

    def _arm_in_view(self, context: Context, plan: _Plan) -> bool:
        """Whether a moving link of the arm (as measured) or the held object may be in
        the camera's view; bounding boxes of their geometries grown by ``view_margin_m``."""
        q = np.asarray(self._robot_state.Eval(context))[:self._nq]
        self._plant.SetPositions(self._planning_context, self._robot, q)
        corners = []
        for body, boxes in self._arm_boxes:
            X_WB = self._plant.EvalBodyPoseInWorld(self._planning_context, body)
            corners.extend(box_corners(X_WB @ X_BG, half) for X_BG, half in boxes)
        if plan.target_body in self._objects and not plan.lost:
            X_WO = self._poses.Eval(context)[plan.target_body]
            corners.extend(box_corners(X_WO @ X_OG, half)
                           for X_OG, half in self._cached_boxes(self._objects[plan.target_body]))
        return bool(np.any(self._camera.boxes_in_view(np.asarray(corners),
                                                      margin=self._config.view_margin_m)))

    def _body_boxes(self, body: RigidBody) -> list[tuple[RigidTransform, np.ndarray]]:
        """Bounding boxes (pose in the body frame, half extents) of a body's geometries."""
        inspector = self._plant.get_geometry_query_input_port().Eval(
            self._planning_context).inspector()
        return body_boxes(self._plant, inspector, body)

    def _prepare_next(self, context: Context, plan: _Plan, t: float) -> _Plan:
        """Captures and plans the next pick from the drop pose, while carrying.

        Nothing is logged for a capture that finds no plan: the capture after the
        release tries again (and logs the failure) as it would have.
        """
        plan = dataclasses.replace(plan, prepare_tried=True)
        task = self._task
        if len(plan.attempts) + 1 >= task.max_attempts or t - self._start >= task.max_time_s:
            return plan
        poses = self._poses.Eval(context)
        held = None if plan.lost else plan.target_body  # A lost object is where it fell.
        if not any(self._tote.contains(poses[i].translation()) for i in self._objects
                   if i != held):
            return plan
        # A seal lost on the way fails this attempt: its point is suppressed, as it will be.
        lost_point = (plan.target.p_W,) if plan.lost and plan.target is not None else ()
        plan, candidates, usable = self._detect(context, plan, also_suppress=lost_point)
        if not usable:
            return plan
        start = time.perf_counter()
        self._sync_planning_context(context, poses)
        if held in self._objects:  # On its way to the drop bin, out of every path.
            self._plant.SetFreeBodyPose(self._planning_context, self._objects[held], _PARKED)
        picked = self._select(usable, self.drop_q(plan.drop_spot))  # Where this carry ends.
        plan = self._timed(plan, start, move=picked[1] if picked else None, own=False)
        if picked is None:
            return plan
        candidate, approach, descend, body = picked
        attempt = {"capture_s": round(t, 4), "candidates": len(candidates),
                   "captured_during_carry": True,
                   "detect_wall_s": round(plan.detection_times[-1], 5),
                   "plan_wall_s": round(plan.planning_times[-1], 5),
                   **self._target_record(candidate, descend, body)}
        return dataclasses.replace(plan, prepared={
            "attempt": attempt, "approach": approach.trajectory, "target": candidate,
            "body": body})

    def _may_leave_early(self, plan: _Plan, t: float) -> bool:
        """Whether the capture after this release would plan anyway (no task limit can
        stop it, whatever this attempt's outcome)."""
        task = self._task
        return (len(plan.attempts) + 2 <= task.max_attempts
                and t - self._start < task.max_time_s
                and plan.consecutive_failures + 1 < task.max_consecutive_failures)

    def _leave_for_prepared(self, context: Context, plan: _Plan, t: float) -> _Plan:
        """Straight on to the prepared pick; this delivery is judged later, at rest."""
        prepared = plan.prepared
        plan = self._pend(context, plan, t)
        attempt = {"start_s": round(t, 4), **prepared["attempt"]}
        plan = dataclasses.replace(plan, prepared=None)
        return self._begin(plan, t, mode="approach", trajectory=prepared["approach"],
                           vacuum=0.0, target=prepared["target"], target_body=prepared["body"],
                           lost=False, attempt=attempt)

    def _pend(self, context: Context, plan: _Plan, t: float) -> _Plan:
        """The plan with this attempt's delivery left to judge at rest (an earlier one
        still pending is judged now, where its object is)."""
        if plan.pending is not None:
            plan = self._judge_pending(context, plan, t)
        plan = self._close_phase(plan, t)
        release_s = plan.t0
        pending = {"attempt": plan.attempt, "target": plan.target,
                   "target_body": plan.target_body, "lost": plan.lost, "end_s": t,
                   "judge_s": release_s + self._config.release_wait_s,
                   "deadline_s": release_s + self._config.rest_timeout_s, "watch": None,
                   "logged": len(plan.attempts)}
        return dataclasses.replace(plan, pending=pending, watch=None)

    def _track_pending(self, context: Context, plan: _Plan, t: float) -> _Plan:
        """Judges the pending delivery once its object is at rest (or at its deadline)."""
        pending = plan.pending
        if t < pending["judge_s"] - 1e-9:
            return plan
        watch = self._observe(context, pending["watch"], pending["target_body"], t)
        if t >= pending["deadline_s"] - 1e-9 or self._rested(watch, t):
            return self._judge_pending(context, plan, t)
        return dataclasses.replace(plan, pending={**pending, "watch": watch})

    def _observe(self, context: Context, watch: dict | None, body: int | None,
                 t: float) -> dict | None:
        """The watch on a delivered object updated to now: its position and since when
        it has moved slower than rest_speed_m_s (None: no object to watch)."""
        if body not in self._objects:
            return None
        p_W = self._poses.Eval(context)[body].translation().copy()
        if watch is None or watch["body"] != body or t <= watch["t"]:
            return {"body": body, "p_W": p_W, "t": t, "still_since": None}
        speed = float(np.linalg.norm(p_W - watch["p_W"])) / (t - watch["t"])
        since = None
        if speed < self._config.rest_speed_m_s:
            since = watch["t"] if watch["still_since"] is None else watch["still_since"]
        return {"body": body, "p_W": p_W, "t": t, "still_since": since}

    def _rested(self, watch: dict | None, t: float) -> bool:
        """Whether the watched object has been at rest for rest_hold_s (no object: True)."""
        return watch is None or (watch["still_since"] is not None and
                                 t - watch["still_since"] >= self._config.rest_hold_s - 1e-9)

    def _judge_pending(self, context: Context, plan: _Plan, t: float) -> _Plan:
        pending = plan.pending
        outcome = self._judge_delivery(context, pending["target_body"], lost=pending["lost"])
        attempt = dict(pending["attempt"] or {}, judged_s=round(t, 4))
        plan = dataclasses.replace(plan, pending=None)
        return self._record(plan, attempt, target=pending["target"], outcome=outcome,
                            end_s=pending["end_s"], at=pending["logged"])

    def _suppressed(self, plan: _Plan, p_W: np.ndarray) -> bool:
        radius = self._config.suppress_radius_m
        return any(np.linalg.norm(p_W - q) < radius for q in plan.failed_points)

    def _approach_axes(self, candidate: SuctionCandidate) -> list[np.ndarray]:
        """The directions the cup may point (tip z), best first: down, or into the
        surface and then leaning toward vertical; none if the face is too steep."""
        config = self._config
        if config.approach == "vertical":
            return [_DOWN]
        tilt = _tilt_deg(-candidate.n_W)
        if tilt > config.max_tilt_deg:
            return []
        if config.approach == "auto" and tilt <= config.vertical_cone_deg:
            return [_DOWN]
        axes = [-candidate.n_W]
        if config.fallback_lean_deg > 0 and tilt > 0:
            lean = min(1.0, config.fallback_lean_deg / tilt)
            axes.append(slerp_axis(-candidate.n_W, _DOWN, lean))
        return axes

    def _plan_pick(self, candidate: SuctionCandidate, q_now: np.ndarray, *,
                   refusals: list[str] | None = None):
        """(approach move, descend line, body): pre-grasp and grasp IK, the joint move
        and the descend line for the first approach axis that has them, or None (and
        ``refusals`` gets why each axis failed)."""
        body = self._body_at(candidate.p_W)
        ignore = () if body is None else (self._objects[body],)
        axes = self._approach_axes(candidate)
        if not axes and refusals is not None:
            refusals.append("too_steep")  # The face leans more than max_tilt_deg.
        for z_W in axes:
            picked = self._plan_pick_along(candidate, z_W, q_now, ignore)
            if not isinstance(picked, str):
                return (*picked, body)
            if refusals is not None:
                refusals.append(picked)
        return None

    def _plan_pick_along(self, candidate: SuctionCandidate, z_W: np.ndarray,
                         q_now: np.ndarray, ignore: tuple):
        """(approach, descend) with the cup along z_W, or why not: ``pregrasp_<IK
        reason>``, ``descend`` (no straight line down to the face) or ``approach`` (no
        collision-free joint move to the pre-grasp)."""
        config = self._config
        pre = self._ik.solve(self._planning_context, p_WS=candidate.p_W, z_W=z_W,
                             standoff_m=config.pregrasp_standoff_m, q_seed=q_now,
                             ignore_bodies=ignore)
        if not pre.success:
            return f"pregrasp_{pre.reason}"
        end = candidate.p_W + config.descend_overshoot_m * z_W
        descend = plan_straight_line(
            self._ik, self._planning_context,
            p_start_W=candidate.p_W - config.pregrasp_standoff_m * z_W, p_end_W=end, z_W=z_W,
            q_start=pre.q, limits=self._limits, ignore_bodies=ignore,
            retime=config.descend_retime)
        if descend is None:
            return "descend"
        approach = self._free_joint_move(q_now, pre.q, ignore=ignore,
                                         over_W=candidate.p_W)
        if approach is None:
            return "approach"
        return approach, descend

    def _free_joint_move(self, q_start: np.ndarray, q_goal: np.ndarray, *,
                         ignore: tuple = (), over_W: np.ndarray) -> SmoothMove | None:
        """A joint move checked for collisions at samples; through a high waypoint over
        ``over_W`` when the direct move would hit something; None if both do."""
        direct = self._move(q_start, q_goal, via=None, ignore=ignore)
        if direct is not None:
            return direct
        # From a start in contact (the cup on the drop bin's pile after a release, or on
        # the clutter), rise out of it first.
        up = self._raised_out_of_contact(q_start)
        if up is not None:
            lifted = self._move(q_start, q_goal, via=[up], ignore=ignore)
            if lifted is not None:
                return lifted
        high = self._ik.solve(self._planning_context,
                              p_WS=np.array([over_W[0], over_W[1], self._tote.X_WB.
                                             translation()[2] + self._tote.rim_z + 0.15]),
                              z_W=_DOWN, q_seed=q_goal, check_collisions=True)
        if not high.success:
            return None
        return self._move(q_start, q_goal, via=[q for q in (up, high.q) if q is not None],
                          ignore=ignore)

    def _raised_out_of_contact(self, q: np.ndarray) -> np.ndarray | None:
        """When the robot at q touches something (not itself), a collision-free posture
        with the tip raised out of it, the cup's axis kept: straight up, or (at the edge
        of the reach) up and back toward the arm's base, the first of _RAISE_DISTANCES_M
        that has one; else None."""
        q = np.asarray(q, dtype=float).reshape(-1, 1)
        still = PiecewisePolynomial.ZeroOrderHold([0.0, 1.0], np.hstack([q, q]))
        if first_collision(self._plant, self._planning_context, still, robot=self._robot,
                           samples=2, distances=self._ik.distances) is None:
            return None
        X_WT = self._tip_pose(q.ravel())
        p_WT = X_WT.translation()
        inward = self._ik.base_position_W - p_WT
        inward[2] = 0.0
        inward /= max(float(np.linalg.norm(inward)), 1e-9)
        up = -_DOWN
        for direction in (up, (up + inward) / math.sqrt(2.0)):
            for distance in _RAISE_DISTANCES_M:
                raised = self._ik.solve(self._planning_context,
                                        p_WS=p_WT + distance * direction,
                                        z_W=X_WT.rotation().matrix()[:, 2], q_seed=q.ravel(),
                                        check_collisions=True)
                if raised.success:
                    return raised.q
        return None

    def _move(self, q_start: np.ndarray, q_goal: np.ndarray, *, via: list | None,
              ignore: tuple | None, attached: Sequence[Attached] = ()) -> SmoothMove | None:
        """One move through the via points by the ``move_planner`` (a Toppra-timed
        spline, or KinematicTrajectoryOptimization), checked for collisions (with the
        ``attached`` held object); if that fails, collides or (KTO) overruns its time
        budget, the Toppra move, then the move that stops at the via points (both
        ``fallback``); None if that collides too. With ``ignore`` None nothing is
        checked."""
        config = self._config

        def collides(trajectory: Trajectory) -> bool:
            return ignore is not None and self._collides(trajectory, ignore, attached)

        fell_back = False
        if config.move_planner == "kto":
            move = plan_optimised_move(
                q_start, q_goal, limits=self._limits, lower=self._ik.lower, upper=self._ik.upper,
                via=via, control_points=config.kto_control_points,
                max_iterations=config.kto_max_iterations,
                time_budget_s=config.kto_time_budget_s)
            if move is not None and not collides(move.trajectory):
                return move
            fell_back = True
        if config.smooth_moves:
            move = plan_smooth_move(q_start, q_goal, limits=self._limits, via=via)
        else:
            move = SmoothMove(plan_joint_move(q_start, q_goal, limits=self._limits, via=via),
                              "stops")
        if not collides(move.trajectory):
            return SmoothMove(move.trajectory, "fallback") if fell_back else move
        if move.method != "toppra":
            return None
        stopping = plan_joint_move(q_start, q_goal, limits=self._limits, via=via)
        return None if collides(stopping) else SmoothMove(stopping, "fallback")

    def _collides(self, trajectory: Trajectory, ignore: tuple,
                  attached: Sequence[Attached] = ()) -> bool:
        samples = max(10, int(trajectory.end_time() / 0.02))
        return first_collision(self._plant, self._planning_context, trajectory,
                               robot=self._robot, samples=samples, ignore_bodies=ignore,
                               attached=attached, distances=self._ik.distances,
                               allow_start_contacts=bool(attached),
                               leave_start_contacts=True) is not None

    def _plan_lift(self, context: Context, plan: _Plan, t: float
                   ) -> PiecewisePolynomial | None:
        """The path q(s) of a straight lift (untimed), up or along the cup axis
        (``lift_direction`` first); if the arm cannot keep a tilted cup's angle that
        far, straight up while turning the cup upright."""
        self._sync_planning_context(context, self._poses.Eval(context))
        q_now = self._hold_q(plan, t)
        X_WT = self._tip_pose(q_now)
        z_W = X_WT.rotation().matrix()[:, 2]
        p_start = X_WT.translation()
        ignore = () if plan.target_body is None else (self._objects[plan.target_body],)
        rim_z_W = self._tote.point_above_centre(0.0)[2]
        up = -_DOWN
        ways = [(up, None), (-z_W, None)]  # (direction, cup axis at the end)
        if self._config.lift_direction == "axis":
            ways.reverse()
        if _tilt_deg(z_W) > 1.0:  # Tilted: the two differ, and the cup can turn upright.
            ways.append((up, _DOWN))
        else:
            ways = ways[:1]
        # Prefer a lift that clears the wall; where the arm cannot reach that high (a
        # tall object grasped high near the edge of the reach), the highest it reaches:
        # the longest of the shorter lifts that works, lengthened toward the full one by
        # bisection, so that the carry starts as far above the rim as it can.
        lift_height = self._config.lift_height_m

        def line(direction, length, z_end):
            return plan_straight_path(
                self._ik, self._planning_context, p_start_W=p_start,
                p_end_W=p_start + length * direction, z_W=z_W, z_end_W=z_end,
                q_start=q_now, limits=self._limits, ignore_bodies=ignore)

        fulls = []
        for direction, z_end in ways:
            rise = max(float(direction[2]), 0.3)
            clear = (rim_z_W + self._config.carry_clearance_m - p_start[2]) / rise
            fulls.append(max(lift_height, clear))
            lift = line(direction, fulls[-1], z_end)
            if lift is not None:
                return lift
        for length_of in _SHORT_LIFTS:
            for (direction, z_end), full in zip(ways, fulls, strict=True):
                length = length_of * lift_height
                if length >= full - 1e-9:
                    continue  # The full lift was this one already.
                lift = line(direction, length, z_end)
                if lift is not None:
                    return lengthened_line(lambda m, d=direction, z=z_end: line(d, m, z), lift,
                                           short_m=length, long_m=full)[0]
        return None

    def _plan_carry(self, context: Context, q_lifted: np.ndarray, *,
                    held: int | None, spot: int = 0) -> SmoothMove:
        """The joint move to the pose over the given drop spot (:meth:`drop_q`); through
        an upright cup first if it is tilted.

        Checked for collisions with the held object on the cup (as it hangs now; what
        touches it as it leaves the clutter is let be); if it would hit something,
        through a pose higher above the lift's end; if that collides too, over the top
        (:meth:`_carry_over_the_top`); where the arm cannot go higher either, the move
        that stops at the upright pose, unchecked, counted as a fallback.
        """
        via = []
        X_WT = self._tip_pose(q_lifted)
        tilt = _tilt_deg(X_WT.rotation().matrix()[:, 2])
        if self._config.upright_before_carry and tilt > self._config.vertical_cone_deg:
            upright = self._ik.solve(self._planning_context, p_WS=X_WT.translation(),
                                     z_W=_DOWN, q_seed=q_lifted, check_collisions=False)
            if upright.success:
                via = [upright.q]
        self._sync_planning_context(context, self._poses.Eval(context))
        attached = self._attached(context, held)
        q_drop = self.drop_q(spot)
        move = self._move(q_lifted, q_drop, via=via, ignore=(), attached=attached)
        if move is None:
            higher = self._ik.solve(self._planning_context,
                                    p_WS=X_WT.translation() + [0.0, 0.0, _HIGHER_CARRY_M],
                                    z_W=_DOWN, q_seed=via[-1] if via else q_lifted,
                                    check_collisions=False)
            if higher.success:
                move = self._move(q_lifted, q_drop, via=[*via, higher.q], ignore=(),
                                  attached=attached)
        if move is None:
            move = self._carry_over_the_top(q_lifted, q_drop, attached=attached, held=held)
        if move is None:
            move = SmoothMove(plan_joint_move(q_lifted, q_drop, limits=self._limits,
                                              via=via), "fallback")
        return move

    def _carry_over_the_top(self, q_lifted: np.ndarray, q_drop: np.ndarray, *,
                            attached: Sequence[Attached], held: int | None
                            ) -> SmoothMove | None:
        """The carry of last resort before an unchecked one: up from the lift's end until
        the held object's lowest point clears the tote's rim and every other object in
        it by _BLEND_CLEARANCE_M, across to over the drop pose, as high over the drop bin
        and its pile, and down onto the drop pose, stopping at each corner (each corner
        as high as the arm reaches, if lower). Where the arm cannot reach that high
        above the lift's end, the first corner is also tried a little toward the arm's
        base and toward the drop pose (_OVER_SHIFTS_M), where it reaches higher. The
        first route clear of collisions is taken; if none is, the first is used anyway,
        as a fallback, being the least likely to hit anything; None when no corner can
        be reached."""
        # How far the held object reaches below the tip with the cup pointing down.
        hang = max([0.0] + [float(np.max(box_corners(a.X_FB @ X_BG, half)[:, 2]))
                            for a in attached for X_BG, half in self._cached_boxes(a.body)])
        p_lift = self._tip_pose(q_lifted).translation()
        p_drop = self._tip_pose(q_drop).translation()
        wanted = {region: self._top_of(region, held=held) + _BLEND_CLEARANCE_M + hang
                  for region in (self._tote, self._drop_bin)}
        across = self._highest_down_pose(p_drop, wanted[self._drop_bin], p_drop[2] + 0.01,
                                         q_seed=q_drop)
        toward = [-p_lift[:2], p_drop[:2] - p_lift[:2]]  # The arm's base, the drop pose.
        toward = [u / np.linalg.norm(u) for u in toward if np.linalg.norm(u) > 1e-6]
        shifts = [np.zeros(2)] + [d * u for d in _OVER_SHIFTS_M for u in toward]
        first = None
        for shift in shifts:
            shifted = bool(np.any(shift))  # A shifted corner may be no higher.
            up = self._highest_down_pose(p_lift[:2] + shift, wanted[self._tote],
                                         p_lift[2] + (0.0 if shifted else 0.01),
                                         q_seed=q_lifted)
            corners = [q for q in (up, across) if q is not None]
            if not corners or (up is None and shifted):
                continue
            trajectory = plan_joint_move(q_lifted, q_drop, limits=self._limits, via=corners)
            if not self._collides(trajectory, (), attached):
                return SmoothMove(trajectory, "over")
            if first is None:
                first = SmoothMove(trajectory, "fallback")
            if up is not None and self._tip_pose(up).translation()[2] >= \
                    wanted[self._tote] - 1e-6:
                break  # As high as wanted, and still not clear: shifting will not help.
        return first

    def _highest_down_pose(self, p_xy: np.ndarray, wanted_z: float, lowest_z: float, *,
                           q_seed: np.ndarray) -> np.ndarray | None:
        """The arm pose with the cup pointing down over the point p_xy at wanted_z, or
        as high as the arm reaches on the way down to lowest_z (2 cm steps, lowest_z
        last); None if none is, or wanted_z is below lowest_z."""
        if wanted_z < lowest_z:
            return None
        for height in [*np.arange(wanted_z, lowest_z, -0.02), lowest_z]:
            solution = self._ik.solve(self._planning_context, p_WS=[*p_xy[:2], height],
                                      z_W=_DOWN, q_seed=q_seed, check_collisions=False)
            if solution.success:
                return solution.q
        return None

    def _plan_lift_into_carry(self, context: Context, lift: PiecewisePolynomial, *,
                              held: int | None, spot: int = 0
                              ) -> tuple[PiecewisePolynomial, float] | None:
        """(the lift flowing into the carry as one move, when the carry starts in it),
        planned when the lift starts, with the held object as it sits on the cup now;
        None where it cannot be (``smooth_moves`` or ``lift_into_carry`` off, KTO moves,
        an object not seen
        on the cup, a lift that never clears the tote, a collision).

        The path is the straight lift (``lift``, a path q(s)) until the held object's
        lowest point and the cup are _BLEND_CLEARANCE_M above the tote's rim and every
        other object in the tote; from there it turns smoothly (:func:`blend_into_line`)
        onto the direct carry, the straight joint move from the lift's end to the drop
        pose (from the cup turned upright there, if it is tilted, joined early), and
        follows it (:func:`plan_path_into_line`). Toppra times the whole
        within the joint limits (checked on the result), so the arm does not stop
        between lift and carry. The part past the straight lift is checked for
        collisions with the held object on the cup.
        """
        config = self._config
        if (not config.smooth_moves or not config.lift_into_carry
                or config.move_planner != "toppra"):
            return None
        q_lifted = lift.value(lift.end_time()).ravel()
        q_from, joins = q_lifted, _BLEND_JOINS
        X_WT = self._tip_pose(q_lifted)
        if (config.upright_before_carry
                and _tilt_deg(X_WT.rotation().matrix()[:, 2]) > config.vertical_cone_deg):
            # The carry's line starts from the cup turned upright where the lift ends.
            upright = self._ik.solve(self._planning_context, p_WS=X_WT.translation(),
                                     z_W=_DOWN, q_seed=q_lifted, check_collisions=False)
            if not upright.success:
                return None
            q_from, joins = upright.q, _BLEND_JOINS_UPRIGHT
        self._sync_planning_context(context, self._poses.Eval(context))
        attached = self._attached(context, held)
        if held in self._objects and not attached:
            return None  # A held object not seen on the cup cannot be followed.
        s_clear = self._clear_of_tote_s(lift, attached, held=held)
        if s_clear is None:
            return None
        return plan_path_into_line(
            self._plant, self._planning_context, lift, s_clear, self.drop_q(spot),
            robot=self._robot, limits=self._limits, attached=attached,
            distances=self._ik.distances, joins=joins, grid=_BLEND_GRID,
            sample_rad=_BLEND_SAMPLE_RAD, q_from=q_from)

    def _clear_of_tote_s(self, lift: PiecewisePolynomial, attached: Sequence[Attached], *,
                         held: int | None) -> float | None:
        """The first knot of the lift path q(s) from which on the cup and the held object
        (as attached) stay _BLEND_CLEARANCE_M above the tote's rim and the other objects
        in the tote (the planning model's poses); None if the lift never gets there."""
        top = self._top_of(self._tote, held=held) + _BLEND_CLEARANCE_M
        held_boxes = [(a.X_FB @ X_BG, half) for a in attached
                      for X_BG, half in self._cached_boxes(a.body)]
        clear = None
        for s in np.asarray(lift.get_segment_times())[::-1]:  # From the top down.
            X_WT = self._tip_pose(lift.value(s).ravel())
            lowest = X_WT.translation()[2]
            for X_TG, half in held_boxes:
                lowest = min(lowest, float(np.min(box_corners(X_WT @ X_TG, half)[:, 2])))
            if lowest < top:
                break
            clear = float(s)
        return clear

    def _top_of(self, *regions: BinRegion, held: int | None) -> float:
        """The height of the highest of the regions' rims and of the objects in them
        other than ``held`` (bounding boxes, the planning model's poses)."""
        rims = [region.point_above_centre(0.0)[2] for region in regions]
        return max(rims + [top for _, top in self._object_tops(*regions, held=held)])

    def _object_tops(self, *regions: BinRegion, held: int | None):
        """(origin, height of the highest bounding-box corner) of each object in the
        regions other than ``held``, from the planning model's poses."""
        for index, body in self._objects.items():
            X_WB = self._plant.GetFreeBodyPose(self._planning_context, body)
            if index == held or not any(r.contains(X_WB.translation()) for r in regions):
                continue
            p_WB = X_WB.translation()
            yield p_WB, max((float(np.max(box_corners(X_WB @ X_BG, half)[:, 2]))
                             for X_BG, half in self._cached_boxes(body)), default=p_WB[2])

    def _cached_boxes(self, body: RigidBody) -> list[tuple[RigidTransform, np.ndarray]]:
        """:meth:`_body_boxes`, computed once per body."""
        index = int(body.index())
        if index not in self._boxes_cache:
            self._boxes_cache[index] = self._body_boxes(body)
        return self._boxes_cache[index]

    def _attached(self, context: Context, held: int | None) -> list[Attached]:
        """The held object as it hangs from the cup now (measured arm and object poses),
        in the planning model's tip frame; none if nothing is held."""
        if held not in self._objects:
            return []
        q = np.asarray(self._robot_state.Eval(context))[:self._nq]
        body = self._objects[held]
        X_WT = self._tip_pose(q)
        if self._body_near(X_WT.translation(), _ON_CUP_M) != held:
            return []  # Not on the cup as measured (nothing to carry along).
        X_TB = X_WT.inverse() @ self._plant.GetFreeBodyPose(self._planning_context, body)
        return [Attached(body=body, frame=self._tip_frame, X_FB=X_TB)]

    def _eased_off(self, plan: _Plan, t: float) -> PiecewisePolynomial:
        """A move back along the descent, askew_ease_off_m from where the cup is now
        (or to the descent's start, if that is nearer); a hold where that is 0."""
        if self._config.askew_ease_off_m <= 0.0:
            return self._hold(plan, t)
        descend = plan.trajectory
        now = min(max(t - plan.t0, descend.start_time()), descend.end_time())
        q_now = descend.value(now).ravel()
        X_WT = self._tip_pose(q_now)
        p_WT, z_W = X_WT.translation().copy(), X_WT.rotation().matrix()[:, 2].copy()

        def back_m(s: float) -> float:
            return float((p_WT - self._tip_pose(descend.value(s).ravel()).translation()) @ z_W)

        early, late = descend.start_time(), now
        if back_m(early) > self._config.askew_ease_off_m:
            for _ in range(20):  # The tip moves monotonically along the line.
                middle = 0.5 * (early + late)
                if back_m(middle) > self._config.askew_ease_off_m:
                    early = middle
                else:
                    late = middle
        return plan_joint_move(q_now, descend.value(early).ravel(), limits=self._limits)

    def _askew(self, plan: _Plan) -> bool:
        """Whether this attempt's cup meets its face further off the normal than
        press_on_within_deg."""
        off = (plan.attempt or {}).get("cup_off_normal_deg", 0.0)
        return off > self._config.press_on_within_deg

    def _seated(self, context: Context, plan: _Plan) -> bool:
        """Whether the sealed object rests against the cup face (within seated_gap_m, or
        askew_seated_gap_m where the cup meets it askew)."""
        suction = self._suction.Eval(context)
        config = self._config
        gap = config.askew_seated_gap_m if self._askew(plan) else config.seated_gap_m
        return getattr(suction, "distance_m", 0.0) <= gap

    def _tip_pose(self, q: np.ndarray) -> RigidTransform:
        self._plant.SetPositions(self._planning_context, self._robot, q)
        return self._tip_frame.CalcPoseInWorld(self._planning_context)

    def _body_at(self, p_W: np.ndarray) -> int | None:
        """The object whose surface is nearest the point (within 1 cm), from the model."""
        return self._body_near(p_W, 0.01)

    def _body_near(self, p_W: np.ndarray, within_m: float) -> int | None:
        """The object whose surface is nearest the point (within within_m), from the model."""
        query = self._plant.get_geometry_query_input_port().Eval(self._planning_context)
        best, best_distance = None, within_m
        inspector = query.inspector()
        for result in query.ComputeSignedDistanceToPoint(p_W, within_m):
            body = self._plant.GetBodyFromFrameId(inspector.GetFrameId(result.id_G))
            index = int(body.index())
            if index in self._objects and abs(result.distance) < best_distance:
                best, best_distance = index, abs(result.distance)
        return best

    def _sync_planning_context(self, context: Context, poses) -> None:
        for index, body in self._objects.items():
            self._plant.SetFreeBodyPose(self._planning_context, body, poses[index])

    def _sealed_body(self, context: Context) -> int | None:
        suction = self._suction.Eval(context)
        if suction is None or not getattr(suction, "sealed", False):
            return None
        index = getattr(suction, "body_index", None)
        return None if index is None else int(index)

    # ---- Endings ---------------------------------------------------------------

    def _judge_delivery(self, context: Context, target_body: int | None, *, lost: bool) -> str:
        if target_body is None:
            return "dropped"
        p_W = self._poses.Eval(context)[target_body].translation()
        if self._drop_bin.contains(p_W):
            return "success"
        return "dropped" if lost else "missed_drop_bin"

    def _retreat(self, context: Context, plan: _Plan, t: float, *, outcome: str) -> _Plan:
        """Back away to the pose clear of the camera, logging a failed attempt."""
        q_now = self._hold_q(plan, t)
        X_WT = self._tip_pose(q_now)
        via = None
        lift = self._ik.solve(self._planning_context,
                              p_WS=X_WT.translation() + np.array([0, 0, 0.06]),
                              z_W=X_WT.rotation().matrix()[:, 2], q_seed=q_now,
                              check_collisions=False)
        if lift.success:
            via = [lift.q]
        move = self._move(q_now, self.drop_q(plan.carries), via=via, ignore=None).trajectory
        failed = plan.failed_points + ((plan.target.p_W,) if plan.target is not None else ())
        plan = dataclasses.replace(plan, failed_points=failed)
        if outcome == "no_seal" and plan.target_body in self._objects:
            p_WO = self._poses.Eval(context)[plan.target_body].translation().copy()
            plan = dataclasses.replace(plan, no_seals=plan.no_seals + ((plan.target_body,
                                                                         p_WO),))
        plan = self._finish_attempt(plan, t, outcome=outcome, mode="retreat")
        return self._begin(plan, t, mode="retreat", trajectory=move, vacuum=0.0)

    def _fail_at_capture(self, plan: _Plan, t: float, attempt: dict, outcome: str, *,
                         points: list[np.ndarray]) -> _Plan:
        failed = plan.failed_points + tuple(points)
        plan = dataclasses.replace(plan, attempt=attempt, failed_points=failed)
        plan = self._finish_attempt(plan, t, outcome=outcome, mode="capture")
        # Hold still a while before capturing again (t0 in the future).
        return dataclasses.replace(plan, trajectory=self._hold(plan, t),
                                   t0=t + self._config.recapture_wait_s)

    def _finish_attempt(self, plan: _Plan, t: float, *, outcome: str, mode: str) -> _Plan:
        plan = self._close_phase(plan, t)
        plan = self._record(plan, plan.attempt, target=plan.target, outcome=outcome, end_s=t)
        return dataclasses.replace(plan, mode=mode, attempt=None, lost=False, target=None,
                                   prepared=None)

    def _record(self, plan: _Plan, attempt: dict | None, *, target: SuctionCandidate | None,
                outcome: str, end_s: float, at: int | None = None) -> _Plan:
        """The plan with one more attempt logged, and its failure counted.

        ``at``: where it goes in the log (a delivery judged late goes before the
        attempts that ended after it); the run of consecutive failures is counted
        in that order.
        """
        attempt = {k: v for k, v in (attempt or {}).items() if not k.startswith("_")}
        attempt.update(end_s=round(end_s, 4), outcome=outcome)
        at = len(plan.attempts) if at is None else at
        later = len(plan.attempts) - at  # Attempts logged since, which ended after it.
        failures = plan.consecutive_failures
        if outcome == "success":
            failures = min(failures, later)
        elif failures >= later:  # The failures since, if any, continue its run.
            failures += 1
        failed_points = plan.failed_points
        if outcome in ("dropped", "missed_drop_bin") and target is not None:
            failed_points = failed_points + (target.p_W,)
        attempts = plan.attempts[:at] + (attempt,) + plan.attempts[at:]
        return dataclasses.replace(plan, attempts=attempts, consecutive_failures=failures,
                                   failed_points=failed_points)

    def _done(self, plan: _Plan, t: float, reason: str) -> _Plan:
        """Done, or finishing while a delivery is still to be judged."""
        mode = "done" if plan.pending is None else "finishing"
        return dataclasses.replace(plan, mode=mode, done_reason=reason,
                                   trajectory=self._hold(plan, t), t0=t, vacuum=0.0)

    def _solve_drop_poses(self) -> list[np.ndarray]:
        """The joint poses over the drop spots, cup down (each seeded from the first)."""
        config = self._config
        points = self._drop_bin.drop_points(config.drop_spots, config.drop_height_m,
                                            spread=config.drop_spread)
        self._drop_points = points
        self._plant.SetPositions(self._planning_context, self._robot, self._home_q)
        poses = []
        for p_W in points:
            result = self._ik.solve(self._planning_context, p_WS=p_W, z_W=_DOWN,
                                    q_seed=poses[0] if poses else self._home_q,
                                    check_collisions=False)
            if not result.success:
                raise UnreachableDropSpot(
                    f"expected every drop spot within the arm's reach with the cup down, "
                    f"but there is no IK solution at {np.round(p_W, 3)} (drop_spots "
                    f"{config.drop_spots}, drop_spread {config.drop_spread}, drop_height_m "
                    f"{config.drop_height_m}: lower them, or move drop_bin.pose)")
            poses.append(result.q)
        return poses
