"""Planning speed on the station: IK over tote points and the planning of whole picks.

    python -m station.bench_planning [scenarios/cylinders.yaml] [--points 100]

Prints Markdown: IK solve times over random tote points (vertical approach, the
clutter parked out of the way), then the planning time of a full pick of every
settled object the oracle offers a face on, at its best face, from above (any object
family; pre-grasp IK, grasp IK, descend line, lift path (where the full lift is out of
reach, the highest the arm reaches, as the supervisor's), and,
as the supervisor does, the lift flowing into the carry, checked for collisions
with the held object on the cup and timed as one move, or where that fails the
lift line, then the carry move and its check), the motion time of lift and carry
blended and stopping between them, the motion time of the descend and lift lines under each retiming
(trapezoid, Toppra), of the carry (the direct joint move, or by
KinematicTrajectoryOptimization) and of a return over a high waypoint
(stopping there, one smooth Toppra move, or KinematicTrajectoryOptimization).
Wall-clock on this machine.

The planning package itself does not depend on the station; this entry point
does (it needs a plant to plan on), so it imports the station inside main().
"""

import argparse
import math
import sys
import time
from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import BodyIndex, RigidBody
from pydrake.systems.framework import Context

from planning.camera_view import body_boxes, box_corners
from planning.ik import SuctionIk
from planning.pick_and_place import lengthened_line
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
)
from station.bins import bin_region
from station.build import TIP_FRAME, build_station, home_desired_state
from station.errors import ScenarioError
from station.oracle import OracleCandidates
from station.scenario import load_scenario

DOWN = np.array([0.0, 0.0, -1.0])
STANDOFF_M = 0.06
LIFT_M = 0.08  # at least; up to CARRY_CLEARANCE_M above the tote's rim, as the supervisor
CARRY_CLEARANCE_M = 0.16  # planner.carry_clearance_m's default
_WALL_MARGIN_M = 0.025
# The supervisor's lift flows into the carry once the held object is this far above
# the rim and the other objects (planning.pick_and_place._BLEND_CLEARANCE_M), joining
# the carry line at these fractions in turn (_BLEND_JOINS).
BLEND_CLEARANCE_M = 0.02
BLEND_JOINS = (0.8, 0.4)
CARRY_TOPPRA = "Toppra (the supervisor's where the lift does not flow into it)"


@dataclass
class PickTiming:
    """Wall time of each planning step of one pick (s); None where a step failed."""

    pregrasp: float
    grasp: float | None = None
    descend: float | None = None
    lift: float | None = None
    carry: float | None = None
    total: float = 0.0
    success: bool = False
    # Motion time (s) of the descend and lift lines by retiming method.
    line_durations: dict | None = None
    # (motion time, planning time with the collision check) of the carry by planner (s).
    carries: dict | None = None
    # Motion time of lift and carry (s): blended as the supervisor plans it (None where
    # it could not be), and stopping between them.
    lift_carry_blended: float | None = None
    lift_carry_stopping: float | None = None


def tote_points(count: int, *, centre: np.ndarray, half: np.ndarray, floor_z: float,
                rng: np.random.Generator) -> np.ndarray:
    """Random points over the tote floor, _WALL_MARGIN_M in from the walls, 1-8 cm up."""
    inner = half - _WALL_MARGIN_M
    return np.column_stack([rng.uniform(centre[0] - inner[0], centre[0] + inner[0], count),
                            rng.uniform(centre[1] - inner[1], centre[1] + inner[1], count),
                            rng.uniform(floor_z + 0.01, floor_z + 0.08, count)])


def top_of(X_WB: RigidTransform, boxes: list[tuple[RigidTransform, np.ndarray]]) -> float:
    """The highest corner (world z) of a body's bounding boxes at pose X_WB."""
    return max(float(np.max(box_corners(X_WB @ X_BG, half)[:, 2])) for X_BG, half in boxes)


def plan_pick(ik: SuctionIk, plant: MultibodyPlant, plant_context: Context, *,
              robot, target: RigidBody, p_WS: np.ndarray, q_now: np.ndarray,
              q_drop: np.ndarray, limits: JointLimits, rim_z: float = -math.inf,
              target_boxes: list | None = None, clutter_top_z: float = -math.inf
              ) -> PickTiming:
    """Times each step of planning one vertical pick of target at p_WS; the lift rises
    until the tip is CARRY_CLEARANCE_M above rim_z, at least LIFT_M (where the arm cannot
    reach that high, as high as it reaches, as the supervisor's), and flows into the carry
    once the target (its bounding boxes, ``target_boxes``) is BLEND_CLEARANCE_M above
    rim_z and ``clutter_top_z``."""
    start = time.perf_counter()
    lift_m = max(LIFT_M, rim_z + CARRY_CLEARANCE_M - float(p_WS[2]))
    ignore = (target,)
    pre = ik.solve(plant_context, p_WS=p_WS, z_W=DOWN, standoff_m=STANDOFF_M, q_seed=q_now,
                   ignore_bodies=ignore)
    timing = PickTiming(pregrasp=time.perf_counter() - start)
    if not pre.success:
        timing.total = time.perf_counter() - start
        return timing
    step = time.perf_counter()
    grasp = ik.solve(plant_context, p_WS=p_WS, z_W=DOWN, q_seed=pre.q, ignore_bodies=ignore)
    timing.grasp = time.perf_counter() - step
    step = time.perf_counter()
    descend = grasp.success and plan_straight_line(
        ik, plant_context, p_start_W=p_WS - STANDOFF_M * DOWN, p_end_W=p_WS, z_W=DOWN,
        q_start=pre.q, limits=limits, ignore_bodies=ignore)
    timing.descend = time.perf_counter() - step
    if not descend:
        timing.total = time.perf_counter() - start
        return timing
    step = time.perf_counter()
    q_grasped = descend.value(descend.end_time()).ravel()
    def lift_line(rise: float):
        return plan_straight_path(ik, plant_context, p_start_W=p_WS,
                                  p_end_W=p_WS - rise * DOWN, z_W=DOWN,
                                  q_start=q_grasped, limits=limits, ignore_bodies=ignore)

    lift_path = lift_line(lift_m)
    if lift_path is None and lift_m > LIFT_M:  # As high as the arm reaches, if it can LIFT_M.
        lift_path = lift_line(LIFT_M)
        if lift_path is not None:
            lift_path, lift_m = lengthened_line(lift_line, lift_path, short_m=LIFT_M,
                                                long_m=lift_m)
    timing.lift = time.perf_counter() - step
    if lift_path is None:
        timing.total = time.perf_counter() - start
        return timing
    step = time.perf_counter()
    q_lifted = lift_path.value(lift_path.end_time()).ravel()
    held = _held(ik, plant, plant_context, target=target, q_grasped=q_grasped)
    blended = None
    s_clear = _clear_knot(ik, plant, plant_context, lift_path, held=held,
                          boxes=target_boxes, top_z=max(rim_z, clutter_top_z))
    if s_clear is not None:
        blended = plan_path_into_line(plant, plant_context, lift_path, s_clear, q_drop,
                                      robot=robot, limits=limits, attached=held,
                                      distances=ik.distances, joins=BLEND_JOINS)
    lift = carry = None
    clear = blended is not None
    if not clear:  # The lift line, then the carry, as the supervisor does.
        lift = retime_path(lift_path, limits, method="toppra")
        carry = plan_joint_move(q_lifted, q_drop, limits=limits)
        clear = _clear(ik, plant, plant_context, carry, held=held)
        if not clear:  # Through a pose higher above the lift's end.
            carry = _higher_carry(ik, plant_context, q_lifted, q_drop, limits=limits)
            clear = carry is not None and _clear(ik, plant, plant_context, carry, held=held)
    timing.carry = time.perf_counter() - step
    timing.total = time.perf_counter() - start
    timing.success = clear
    if not clear:
        return timing
    carry_spent = timing.carry
    if blended is not None:  # For comparison: the lift line, a stop, the carry.
        timing.lift_carry_blended = blended[0].end_time()
        lift = retime_path(lift_path, limits, method="toppra")
        step = time.perf_counter()
        carry = plan_joint_move(q_lifted, q_drop, limits=limits)
        if not _clear(ik, plant, plant_context, carry, held=held):
            carry = _higher_carry(ik, plant_context, q_lifted, q_drop, limits=limits)
        carry_spent = time.perf_counter() - step
    if carry is not None:
        timing.lift_carry_stopping = lift.end_time() + carry.end_time()
    else:
        timing.carries = {}
        return timing
    timing.carries = {CARRY_TOPPRA: (carry.end_time(), carry_spent)}
    step = time.perf_counter()
    optimised = plan_optimised_move(q_lifted, q_drop, limits=limits, lower=ik.lower,
                                    upper=ik.upper)
    if optimised is not None and not _clear(ik, plant, plant_context, optimised.trajectory,
                                            held=held):
        higher = _higher_carry(ik, plant_context, q_lifted, q_drop, limits=limits,
                               planner="kto")
        optimised = None if higher is None else SmoothMove(higher, "kto")
    if optimised is not None and _clear(ik, plant, plant_context, optimised.trajectory,
                                        held=held):
        timing.carries["KinematicTrajectoryOptimization"] = (
            optimised.trajectory.end_time(), time.perf_counter() - step)
    timing.line_durations = {}
    for method in ("trapezoid", "toppra"):
        step = time.perf_counter()
        down = plan_straight_line(ik, plant_context, p_start_W=p_WS - STANDOFF_M * DOWN,
                                  p_end_W=p_WS, z_W=DOWN, q_start=pre.q, limits=limits,
                                  ignore_bodies=ignore, retime=method)
        up = plan_straight_line(ik, plant_context, p_start_W=p_WS,
                                p_end_W=p_WS - lift_m * DOWN, z_W=DOWN, q_start=q_grasped,
                                limits=limits, ignore_bodies=ignore, retime=method)
        if down is not None and up is not None:
            timing.line_durations[method] = (down.end_time(), up.end_time(),
                                             time.perf_counter() - step)
    return timing


def _clear_knot(ik: SuctionIk, plant: MultibodyPlant, plant_context: Context,
                lift_path, *, held: list[Attached], boxes: list | None,
                top_z: float) -> float | None:
    """The first knot of the lift path from which on the tip and the held object's box
    stay BLEND_CLEARANCE_M above top_z (as the supervisor's), or None."""
    if not boxes or not math.isfinite(top_z):
        return None
    q_saved = plant.GetPositions(plant_context, ik.robot).copy()
    clear = None
    try:
        for s in np.asarray(lift_path.get_segment_times())[::-1]:
            plant.SetPositions(plant_context, ik.robot, lift_path.value(s).ravel())
            X_WT = ik.tip_frame.CalcPoseInWorld(plant_context)
            lowest = min(X_WT.translation()[2],
                         min(float(np.min(box_corners(X_WT @ held[0].X_FB @ X_BG, half)[:, 2]))
                             for X_BG, half in boxes))
            if lowest < top_z + BLEND_CLEARANCE_M:
                break
            clear = float(s)
    finally:
        plant.SetPositions(plant_context, ik.robot, q_saved)
    return None if clear is None or clear >= lift_path.end_time() else clear


def _held(ik: SuctionIk, plant: MultibodyPlant, plant_context: Context, *, target: RigidBody,
          q_grasped: np.ndarray) -> list[Attached]:
    """The target on the cup as grasped at q_grasped (where it lies now), for the carry."""
    q_saved = plant.GetPositions(plant_context, ik.robot).copy()
    plant.SetPositions(plant_context, ik.robot, q_grasped)
    X_TB = ik.tip_frame.CalcPoseInWorld(plant_context).inverse() @ plant.EvalBodyPoseInWorld(
        plant_context, target)
    plant.SetPositions(plant_context, ik.robot, q_saved)
    return [Attached(body=target, frame=ik.tip_frame, X_FB=X_TB)]


def _clear(ik: SuctionIk, plant: MultibodyPlant, plant_context: Context, trajectory, *,
           held: list[Attached]) -> bool:
    """Whether the robot, with the held object on the cup, is clear at 40 samples."""
    return first_collision(plant, plant_context, trajectory, robot=ik.robot, samples=40,
                           attached=held, distances=ik.distances) is None


def _higher_carry(ik: SuctionIk, plant_context: Context, q_lifted: np.ndarray,
                  q_drop: np.ndarray, *, limits: JointLimits, planner: str = "toppra"):
    """The carry through a pose 8 cm above the lift's end (the supervisor's second try)."""
    q_saved = ik.plant.GetPositions(plant_context, ik.robot).copy()
    ik.plant.SetPositions(plant_context, ik.robot, q_lifted)
    p_WT = ik.tip_frame.CalcPoseInWorld(plant_context).translation()
    ik.plant.SetPositions(plant_context, ik.robot, q_saved)
    higher = ik.solve(plant_context, p_WS=p_WT + [0.0, 0.0, 0.08], z_W=DOWN, q_seed=q_lifted,
                      check_collisions=False)
    if not higher.success:
        return None
    if planner == "kto":
        move = plan_optimised_move(q_lifted, q_drop, limits=limits, via=[higher.q],
                                   lower=ik.lower, upper=ik.upper)
        return None if move is None else move.trajectory
    return plan_smooth_move(q_lifted, q_drop, limits=limits, via=[higher.q]).trajectory


def pick_points(station, station_context: Context, scenario) -> dict[int, np.ndarray]:
    """The best face (point p_WS) of each object the oracle offers for a vertical
    approach in this station context, by body index."""
    query = station.GetOutputPort("query_object").Eval(station_context)
    poses = station.GetOutputPort("plant.body_poses").Eval(station_context)
    oracle = OracleCandidates(station.plant(), bodies=station.handles.object_bodies,
                              suction=scenario.suction, region=bin_region(scenario.bin))
    return {body: found[0].p_W for body, found in oracle.candidates_by_body(query, poses).items()}


def _ms(values: list[float]) -> str:
    return f"{1e3 * float(np.median(values)):.1f}" if values else "-"


def main(argv: list[str] | None = None) -> int:
    from pydrake.systems.analysis import Simulator


    parser = argparse.ArgumentParser(prog="python -m station.bench_planning", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scenario", nargs="?", default="scenarios/cylinders.yaml")
    parser.add_argument("--points", type=int, default=100)
    args = parser.parse_args(argv)
    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as error:
        print(error, file=sys.stderr)
        return 2
    station = build_station(scenario)
    plant, handles = station.plant(), station.handles
    simulator = Simulator(station)
    root = simulator.get_mutable_context()
    station.GetInputPort("robot.desired_state").FixValue(root, home_desired_state(scenario))
    station.GetInputPort("suction.vacuum_command").FixValue(root, [0.0])
    simulator.AdvanceTo(scenario.clutter.settle_time)  # the release poses stack up to 0.7 m
    settled = plant.GetPositions(plant.GetMyContextFromRoot(root)).copy()

    # A planning context of its own, as a supervisor would keep.
    planning = station.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(planning)
    home_q = np.asarray(scenario.robot.home_positions, dtype=float)
    tip = plant.GetFrameByName(TIP_FRAME, handles.robot)
    ik = SuctionIk(plant, robot=handles.robot, tip_frame=tip, nominal_q=home_q)
    limits = JointLimits()

    # 1. IK over tote points with the clutter parked far away.
    for i, body in enumerate(handles.object_bodies):
        plant.SetFreeBodyPose(plant_context, body, RigidTransform([2.0 + 0.3 * i, 2.0, 0.5]))
    X_WB = scenario.bin.pose.GetDeterministicValue()
    floor_z = X_WB.translation()[2] + scenario.bin.floor_thickness
    points = tote_points(args.points, centre=X_WB.translation(),
                         half=np.asarray(scenario.bin.inner_size) / 2, floor_z=floor_z,
                         rng=np.random.default_rng(scenario.random_seed))
    solutions = [ik.solve(plant_context, p_WS=p, z_W=DOWN) for p in points]
    times = [s.solve_time_s for s in solutions]
    solved = sum(s.success for s in solutions)

    # 2. Whole picks of every object the oracle offers a face on, in the settled clutter.
    plant.SetPositions(plant_context, settled)
    plant.SetPositions(plant_context, handles.robot, home_q)
    offered = pick_points(station, planning, scenario)
    X_WD = scenario.drop_bin.pose.GetDeterministicValue()
    p_drop = X_WD.translation() + [0.0, 0.0, scenario.drop_bin.floor_thickness
                                   + scenario.drop_bin.wall_height + 0.10]
    drop = ik.solve(plant_context, p_WS=p_drop, z_W=DOWN, q_seed=home_q)
    if not drop.success:
        print(f"the drop pose above {np.round(p_drop, 3)} has no IK solution", file=sys.stderr)
        return 1
    rim_z = floor_z + scenario.bin.wall_height
    inspector = plant.get_geometry_query_input_port().Eval(plant_context).inspector()
    boxes = {int(b.index()): body_boxes(plant, inspector, b) for b in handles.object_bodies}
    tops = {i: top_of(plant.EvalBodyPoseInWorld(plant_context, plant.get_body(BodyIndex(i))),
                      b) for i, b in boxes.items()}
    picks = []
    for body in handles.object_bodies:
        if int(body.index()) not in offered:
            continue
        p_WS = offered[int(body.index())]
        others = [z for i, z in tops.items() if i != int(body.index())]
        picks.append(plan_pick(ik, plant, plant_context, robot=handles.robot, target=body,
                               p_WS=p_WS, q_now=home_q, q_drop=drop.q, limits=limits,
                               rim_z=rim_z, target_boxes=boxes[int(body.index())],
                               clutter_top_z=max(others, default=-math.inf)))
    planned = [p for p in picks if p.success]

    print(f"## IK and pick planning ({args.scenario}, seed {scenario.random_seed})\n")
    print("| measure | value |")
    print("|---|---|")
    print(f"| tote points solved (vertical approach) | {solved} / {len(points)} |")
    print(f"| IK solve time, median | {_ms(times)} ms |")
    print(f"| IK solve time, 95th percentile | {1e3 * np.percentile(times, 95):.1f} ms |")
    print(f"| picks planned (the best face of each object the oracle offers, of "
          f"{len(handles.object_bodies)}) | {len(planned)} / {len(picks)} |")
    print(f"| pick planning time, median | {_ms([p.total for p in planned])} ms |")
    print(f"| pick planning time, max | "
          f"{1e3 * max((p.total for p in planned), default=math.nan):.1f} ms |")
    print("\n| step (planned picks) | median |")
    print("|---|---|")
    for label, name in (("pre-grasp IK", "pregrasp"), ("grasp IK", "grasp"),
                        ("descend line (10 IK samples, Toppra)", "descend"),
                        ("lift path (10 IK samples)", "lift"),
                        ("lift flowing into the carry (collision check with the held "
                         "object, Toppra), else lift line (Toppra) + carry move + check "
                         "(40 samples; higher if need be)", "carry")):
        print(f"| {label} | {_ms([getattr(p, name) for p in planned])} ms |")
    both = [p for p in planned if p.lift_carry_blended and p.lift_carry_stopping]
    print("\n| lift + carry, motion (planned picks) | median |")
    print("|---|---|")
    print(f"| picks whose lift flows into the carry | {len(both)} / {len(planned)} |")
    if both:
        print(f"| stopping between them | "
              f"{np.median([p.lift_carry_stopping for p in both]):.3f} s |")
        print(f"| blended | {np.median([p.lift_carry_blended for p in both]):.3f} s |")
    timed = [p.line_durations for p in planned
             if p.line_durations and len(p.line_durations) == 2]
    print("\n| retiming of the lines (same paths, same limits) | descend, median | "
          "lift, median | faster on | descend + lift planning, median |")
    print("|---|---|---|---|---|")
    for method in ("trapezoid", "toppra"):
        other = "toppra" if method == "trapezoid" else "trapezoid"
        faster = sum(d[method][0] + d[method][1] < d[other][0] + d[other][1] for d in timed)
        print(f"| {method} | {np.median([d[method][0] for d in timed]):.3f} s | "
              f"{np.median([d[method][1] for d in timed]):.3f} s | {faster} / {len(timed)} | "
              f"{_ms([d[method][2] for d in timed])} ms |")
    print("\n| carry lift end -> drop pose, checked with the held object | motion, median | "
          "planning + check, median | planned |")
    print("|---|---|---|---|")
    for label in (CARRY_TOPPRA, "KinematicTrajectoryOptimization"):
        rows = [p.carries[label] for p in planned if p.carries and label in p.carries]
        if rows:
            print(f"| {label} | {np.median([r[0] for r in rows]):.3f} s | "
                  f"{_ms([r[1] for r in rows])} ms | {len(rows)} / {len(planned)} |")
    print("\n| return drop pose -> pre-grasp over a high waypoint | motion, median | "
          "planning, median |")
    print("|---|---|---|")
    returns = {"stopping at the waypoint": [], "one smooth Toppra move": [],
               "KinematicTrajectoryOptimization": []}
    for body in handles.object_bodies:
        if int(body.index()) not in offered:
            continue
        p_WS = offered[int(body.index())]
        pre = ik.solve(plant_context, p_WS=p_WS, z_W=DOWN, standoff_m=STANDOFF_M,
                       q_seed=drop.q, ignore_bodies=(body,))
        high = ik.solve(plant_context, p_WS=np.array([p_WS[0], p_WS[1], p_drop[2]]), z_W=DOWN,
                        q_seed=pre.q)
        if not (pre.success and high.success):
            continue
        def optimised(q_start, q_goal, *, limits, via):
            return plan_optimised_move(q_start, q_goal, limits=limits, via=via,
                                       lower=ik.lower, upper=ik.upper)

        for label, plan in (("stopping at the waypoint", plan_joint_move),
                            ("one smooth Toppra move", plan_smooth_move),
                            ("KinematicTrajectoryOptimization", optimised)):
            step = time.perf_counter()
            move = plan(drop.q, pre.q, limits=limits, via=[high.q])
            spent = time.perf_counter() - step
            if move is None:
                continue
            move = getattr(move, "trajectory", move)
            returns[label].append((move.end_time(), spent))
    for label, rows in returns.items():
        if rows:
            print(f"| {label} | {np.median([r[0] for r in rows]):.3f} s | "
                  f"{_ms([r[1] for r in rows])} ms |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
