"""Checks that the graspable labels mean what they say, with the suction physics.

    python -m station.datagen.label_check --data DIR [--samples 200] [--seed 0]
        [--scenario FILE] [--workers 1] [--out report.json]
    [--weights FILE [--scenes N] [--seal-curvature-margin M] [--seal-lip-gap-margin M]]

For pixels sampled from a dataset's masks (half from the positive label, half
from object pixels of the negative label) it rebuilds the scene from the saved
object poses in a rig: a MultibodyPlant with the tote, the cylinders free at
their poses and a suction tool (the station's 20 mm cup and stem) on x-y-z
slides with PD control, no rotation, cup pointing down, and the station's
:class:`~station.suction.SuctionGripper` between them. Each trial starts the
cup 5 cm above the pixel's point with the vacuum on, descends vertically to
8 mm past the surface, waits, lifts 5 cm and holds 0.5 s. It succeeds iff the
object under the pixel ends at least 3 cm higher, held by the cup. Positives
should succeed (>= 95 %), negatives fail (>= 80 %).

With ``--weights``, the trials are instead the detector's first candidate in each
scene (the U-net's map, the seal check, a ``min_score`` of 0.05, as
``perception.evaluate`` scores it): how often the gripper itself, not the
labels' more cautious rule, picks up what the model offers first, per family.

Like the dataset generator, this tool imports the station (scenario, objects,
suction) to rebuild scenes; the rest of perception does not.
"""

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from pydrake.geometry import (
    AddContactMaterial,
    AddRigidHydroelasticProperties,
    Cylinder,
    ProximityProperties,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, CoulombFriction, MultibodyPlant
from pydrake.multibody.tree import (
    FixedOffsetFrame,
    PdControllerGains,
    PrismaticJoint,
    RigidBody,
    SpatialInertia,
)
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, TrajectorySource
from pydrake.trajectories import PiecewisePolynomial

from perception.errors import PerceptionError, cli_entry
from perception.scene_files import SCENARIO_SNAPSHOT, read_scene, write_text
from station.datagen.dataset import label_tilt
from station.datagen.labels import back_project
from station.datagen.physics_labels import label_approach
from station.objects import CylinderSpec, add_welded_bin, object_sdf, spec_from_dict
from station.oracle import rotation_with_z
from station.scenario import Scenario, load_scenario
from station.suction import SuctionGripper, connect_suction_inputs

_UP = np.array([0.0, 0.0, 1.0])

APPROACH_HEIGHT_M = 0.05  # the cup starts this far above the point
OVERSHOOT_M = 0.008  # and is driven this far past the surface
LIFT_M = 0.05
HOLD_S = 0.5
SUCCESS_RISE_M = 0.03
_SPEED = 0.15  # m/s, descent and lift
_SEAL_WAIT_S = 0.1
_TOOL_MASS = 0.3  # kg, the moving cup and stem
_GAINS = {"x": (4000.0, 70.0), "y": (4000.0, 70.0), "z": (800.0, 30.0)}  # N/m, N·s/m
_STEM_RADIUS, _STEM_LENGTH, _CUP_LENGTH = 0.008, 0.055, 0.010


@dataclass(frozen=True)
class TrialResult:
    """One vertical suction attempt at one labelled pixel."""

    file: str
    pixel: tuple[int, int]  # (row v, column u)
    body_index: int  # in the station (the label image)
    positive: bool  # the label said graspable
    rise_m: float
    held: bool  # the cup held that body at the end
    success: bool
    seconds: float  # wall time of the trial
    family: str = "cylinder"  # the object's family
    approach_tilt_deg: float = 0.0  # of the cup's approach from vertical


class SuctionRig:
    """The tote, a scene's objects at saved poses, and a cup on x-y-z slides.

    The slides move in a frame A whose z is ``approach_W`` (vertical by default), so
    the cup comes in along -approach_W, as a tilted approach of the planner does.
    """

    def __init__(self, scenario: Scenario, *, object_poses: np.ndarray,
                 object_specs: np.ndarray, objects: list[dict] | None = None,
                 approach_W: np.ndarray = _UP):
        builder = DiagramBuilder()
        plant, scene_graph = AddMultibodyPlant(scenario.plant_config, builder)
        parser = Parser(plant)
        add_welded_bin(plant, "tote", scenario.bin)
        self._bodies: dict[int, RigidBody] = {}
        self._poses: dict[int, RigidTransform] = {}
        self.families: dict[int, str] = {}
        for i, (X_WO, (radius, length, mass, body_index)) in enumerate(
                zip(object_poses, object_specs, strict=True)):
            if objects is not None:
                spec = spec_from_dict(objects[i])
            else:  # A scene of an older generator: cylinders only.
                spec = CylinderSpec(name=f"cylinder_{i:02d}", radius=float(radius),
                                    length=float(length), mass=float(mass),
                                    rgba=(0.5, 0.5, 0.5, 1))
            (instance,) = parser.AddModelsFromString(
                object_sdf(spec, friction=scenario.clutter.friction), "sdf")
            self._bodies[int(body_index)] = plant.GetBodyByName(spec.name, instance)
            self._poses[int(body_index)] = RigidTransform(np.asarray(X_WO))
            self.families[int(body_index)] = spec.family
        self._R_WA = rotation_with_z(np.asarray(approach_W, dtype=float))
        self._tool, tip = _add_tool(plant, cup_radius=scenario.suction.cup_diameter / 2,
                                    R_WA=self._R_WA)
        plant.Finalize()

        gripper = builder.AddSystem(SuctionGripper(
            plant, tip_frame=tip, config=scenario.suction,
            object_bodies=list(self._bodies.values())))
        connect_suction_inputs(builder, gripper, plant, scene_graph)
        builder.Connect(gripper.spatial_forces_output_port(),
                        plant.get_applied_spatial_force_input_port())
        vacuum = builder.AddSystem(ConstantVectorSource([1.0]))
        builder.Connect(vacuum.get_output_port(), gripper.vacuum_command_input_port())
        self._profile = builder.AddSystem(TrajectorySource(
            PiecewisePolynomial.FirstOrderHold([0.0, 1.0], np.zeros((3, 2))),
            output_derivative_order=1))
        builder.Connect(self._profile.get_output_port(),
                        plant.get_desired_state_input_port(self._tool.model_instance()))
        self._diagram = builder.Build()
        self._plant = plant
        self._gripper = gripper
        self._scene_graph = scene_graph

    def surface_normal(self, p_W: np.ndarray) -> np.ndarray | None:
        """The outward normal of the objects' surface at p_W (seen from above)."""
        context = self._diagram.CreateDefaultContext()
        plant_context = self._plant.GetMyMutableContextFromRoot(context)
        for index, body in self._bodies.items():
            self._plant.SetFreeBodyPose(plant_context, body, self._poses[index])
        query = self._scene_graph.get_query_output_port().Eval(
            self._scene_graph.GetMyContextFromRoot(context))
        return self._gripper.seal_tester().normal_at(query, np.asarray(p_W, dtype=float), _UP)

    def trial(self, p_W: np.ndarray, body_index: int) -> tuple[float, bool]:
        """Sucks at p_W along the rig's approach, then lifts straight up as the supervisor
        does; returns (rise of the body (m), held by the cup at the end)."""
        p_A = self._R_WA.inverse() @ np.asarray(p_W, dtype=float)
        top = p_A + [0.0, 0.0, APPROACH_HEIGHT_M]
        bottom = p_A - [0.0, 0.0, OVERSHOOT_M]
        lifted = bottom + self._R_WA.inverse() @ np.array([0.0, 0.0, LIFT_M])  # world up
        t_down = (top[2] - bottom[2]) / _SPEED
        t_lift = LIFT_M / _SPEED
        times = np.array([0.0, t_down, t_down + _SEAL_WAIT_S, t_down + _SEAL_WAIT_S + t_lift,
                          t_down + _SEAL_WAIT_S + t_lift + HOLD_S])
        knots = np.column_stack([top, bottom, bottom, lifted, lifted])
        self._profile.UpdateTrajectory(PiecewisePolynomial.FirstOrderHold(times, knots))

        context = self._diagram.CreateDefaultContext()
        plant_context = self._plant.GetMyMutableContextFromRoot(context)
        for index, body in self._bodies.items():
            self._plant.SetFreeBodyPose(plant_context, body, self._poses[index])
        self._plant.SetPositions(plant_context, self._tool.model_instance(), top)
        body = self._bodies[int(body_index)]
        z_before = body.EvalPoseInWorld(plant_context).translation()[2]
        simulator = Simulator(self._diagram, context)
        simulator.AdvanceTo(float(times[-1]))
        z_after = body.EvalPoseInWorld(plant_context).translation()[2]
        state = self._gripper.suction_state_output_port().Eval(
            self._gripper.GetMyContextFromRoot(context))
        held = state.body_index is not None and state.body_index == int(body.index())
        return float(z_after - z_before), bool(held)


def _add_tool(plant: MultibodyPlant, *, cup_radius: float, R_WA: RotationMatrix):
    """A cup and stem on prismatic x, y, z joints of frame A (A's z: the approach) with PD
    actuators; gravity off for it.

    Returns the tool body and its suction_tip frame (on the cup face, z along -z_A).
    """
    instance = plant.AddModelInstance("suction_rig")
    frame_A = plant.AddFrame(FixedOffsetFrame("approach", plant.world_frame(),
                                              RigidTransform(R_WA)))
    parent_frame = frame_A
    tool = None
    for name, axis in (("x", [1.0, 0.0, 0.0]), ("y", [0.0, 1.0, 0.0]), ("z", [0.0, 0.0, 1.0])):
        mass = _TOOL_MASS if name == "z" else 0.05
        body = plant.AddRigidBody(f"slide_{name}" if name != "z" else "tool", instance,
                                  SpatialInertia.SolidCylinderWithMass(mass, 0.01, 0.06,
                                                                       [0.0, 0.0, 1.0]))
        joint = plant.AddJoint(PrismaticJoint(name, parent_frame, body.body_frame(),
                                              axis, damping=0.0))
        actuator = plant.AddJointActuator(name, joint)
        actuator.set_controller_gains(PdControllerGains(p=_GAINS[name][0], d=_GAINS[name][1]))
        parent_frame = body.body_frame()
        tool = body
    plant.set_gravity_enabled(instance, False)
    cup = ProximityProperties()
    # Rigid hydroelastic cup and stem against the compliant cylinders: under the full
    # pull (about 19 N) a held object sits 1-3 mm into the cup. (With point contact,
    # the plant's default stiffness for this light rig lets it sink ~10 mm, past where
    # the gripper's rays start, and the seal breaks during the lift.)
    AddContactMaterial(friction=CoulombFriction(1.0, 0.9), properties=cup)
    AddRigidHydroelasticProperties(0.004, cup)
    plant.RegisterCollisionGeometry(tool, RigidTransform([0.0, 0.0, _CUP_LENGTH / 2]),
                                    Cylinder(cup_radius, _CUP_LENGTH), "cup", cup)
    plant.RegisterCollisionGeometry(
        tool, RigidTransform([0.0, 0.0, _CUP_LENGTH + _STEM_LENGTH / 2]),
        Cylinder(_STEM_RADIUS, _STEM_LENGTH), "stem", cup)
    tip = plant.AddFrame(FixedOffsetFrame("suction_tip", tool.body_frame(),
                                          RigidTransform(RotationMatrix.MakeXRotation(math.pi))))
    return tool, tip


# ---------------------------------------------------------------------------
# Sampling and agreement.


def sample_pixels(scene: dict[str, np.ndarray], *, positives: int, negatives: int,
                  rng: np.random.Generator) -> list[tuple[int, int, bool]]:
    """Pixels (v, u, positive) drawn from a scene's positive label and its negative object pixels.

    Negative pixels are object pixels (label >= 0) with ground-truth depth and mask 0.
    """
    truth = scene.get("depth_ground_truth", scene["depth"])
    on_object = (scene["label"] >= 0) & (truth > 0)
    result = []
    for positive, count in ((True, positives), (False, negatives)):
        pool = np.argwhere(on_object & ((scene["mask"] > 0) == positive))
        if count <= 0 or len(pool) == 0:
            continue
        picks = rng.choice(len(pool), size=min(count, len(pool)), replace=False)
        result += [(int(pool[i][0]), int(pool[i][1]), positive) for i in picks]
    return result


def check_scene(scenario: Scenario, scene: dict[str, np.ndarray], *, file: str,
                pixels: Sequence[tuple[int, int, bool]]) -> list[TrialResult]:
    """Runs one suction trial per pixel in a rig rebuilt from the scene, the cup coming in
    as the labels assume (along the normal within the planner's tilt, else vertically)."""
    if not pixels:
        return []
    for key in ("object_poses", "object_specs"):
        if key not in scene:
            raise PerceptionError("missing array (made by an older generator?)", path=file,
                                  key=key)
    objects = json.loads(str(scene["objects_json"])) if "objects_json" in scene else None

    def rig_for(approach_W: np.ndarray) -> SuctionRig:
        return SuctionRig(scenario, object_poses=scene["object_poses"],
                          object_specs=scene["object_specs"], objects=objects,
                          approach_W=approach_W)

    vertical = rig_for(_UP)
    max_tilt = label_tilt(scenario) if objects is not None else None
    truth = scene.get("depth_ground_truth", scene["depth"])
    results = []
    for v, u, positive in pixels:
        (p_W,) = back_project(truth, K=scene["K"], X_WC=scene["X_WC"],
                              pixels=(np.array([v]), np.array([u])))
        body_index = int(scene["label"][v, u])
        start = time.perf_counter()
        approach_W = label_approach(vertical.surface_normal(p_W), vertical_W=_UP,
                                    max_tilt_deg=max_tilt)
        tilt = math.degrees(math.acos(min(1.0, float(approach_W @ _UP))))
        rig = vertical if tilt < 1e-6 else rig_for(approach_W)
        rise, held = rig.trial(p_W, body_index)
        results.append(TrialResult(file=file, pixel=(v, u), body_index=body_index,
                                   positive=positive, rise_m=round(rise, 4), held=held,
                                   success=held and rise >= SUCCESS_RISE_M,
                                   seconds=round(time.perf_counter() - start, 3),
                                   family=vertical.families.get(body_index, "cylinder"),
                                   approach_tilt_deg=round(tilt, 2)))
    return results


def agreement(results: Sequence[TrialResult]) -> dict:
    """Success rate on positives, failure rate on negatives, and counts."""
    positives = [r for r in results if r.positive]
    negatives = [r for r in results if not r.positive]
    return {
        "positives": len(positives),
        "negatives": len(negatives),
        "positive_success_rate": (sum(r.success for r in positives) / len(positives)
                                  if positives else None),
        "negative_failure_rate": (sum(not r.success for r in negatives) / len(negatives)
                                  if negatives else None),
        "agreement": (sum(r.success == r.positive for r in results) / len(results)
                      if results else None),
    }


def check_dataset(data: str | Path, *, samples: int, seed: int = 0,
                  scenario_path: str | Path | None = None, workers: int = 1,
                  per_scene: int = 4, progress: bool = False) -> tuple[dict, list[TrialResult]]:
    """Samples ``samples`` pixels (half positive, half negative) over a dataset's scenes.

    Scenes are drawn at random, ``per_scene`` pixels each (half of each kind),
    so that the rig of one scene serves several trials.
    """
    data = Path(data)
    if samples < 2:
        raise PerceptionError(f"expected at least 2 samples, got {samples}", key="--samples")
    entries, scenario, scenario_path = _dataset(data, scenario_path)
    rng = np.random.default_rng(seed)
    half = max(per_scene // 2, 1)
    plan: list[tuple[str, list[tuple[int, int, bool]]]] = []
    wanted = {True: samples // 2, False: samples - samples // 2}
    order = rng.permutation(len(entries))
    for attempt in range(4 * len(order) + 1):
        if wanted[True] <= 0 and wanted[False] <= 0:
            break
        entry = entries[order[attempt % len(order)]]
        scene = read_scene(data / entry["file"])
        pixels = sample_pixels(scene, positives=min(half, wanted[True]),
                               negatives=min(half, wanted[False]), rng=rng)
        for _, _, positive in pixels:
            wanted[positive] -= 1
        if pixels:
            plan.append((str(data / entry["file"]), pixels))
    summary, results = _run_trials(plan, scenario=scenario, scenario_path=scenario_path,
                                   workers=workers, progress=progress)
    summary.update({"scenes": len(plan), "seed": seed})
    return summary, results


def check_first_candidates(data: str | Path, *, weights: str | Path,
                           scenario_path: str | Path | None = None, workers: int = 1,
                           scenes: int | None = None, margins: dict | None = None,
                           progress: bool = False) -> tuple[dict, list[TrialResult]]:
    """One trial per scene (the first ``scenes``) at the detector's first candidate from
    ``weights``; a scene with none offered counts as a failed pick. The seal check is the
    scenario's detector's, with ``margins`` (seal_curvature_margin, seal_lip_gap_margin)
    in place of its own where given."""
    from perception.encoding import encode_scene, load_scene, points_encoding
    from perception.evaluate import CUP_RADIUS_M, MIN_SCORE, predict
    from perception.postprocess import select_candidates
    from perception.unet import load_weights
    from station.sources import seal_check_of

    data = Path(data)
    entries, scenario, scenario_path = _dataset(data, scenario_path)
    detector = dataclasses.replace(scenario.detector, **(margins or {}))
    seal_check = seal_check_of(detector, scenario.suction)
    model, mode, meta = load_weights(weights)
    plan, offered = [], 0
    for entry in entries[:scenes]:
        scene = load_scene(data, entry)
        x, _, crop = encode_scene(scene, mode, points=points_encoding(meta))
        chosen = select_candidates(predict(model, x[None])[0], crop=crop, depth=scene["depth"],
                                   K=scene["K"], X_WC=scene["X_WC"], cup_radius_m=CUP_RADIUS_M,
                                   k=1, workspace=(scene["workspace_min_W"],
                                                   scene["workspace_max_W"]),
                                   min_score=MIN_SCORE, seal_check=seal_check)
        if not chosen:
            continue
        offered += 1
        u, v = chosen[0].pixel
        if scene["label"][v, u] >= 0:  # Off every object: a failed pick, no trial needed.
            plan.append((str(data / entry["file"]), [(v, u, bool(scene["mask"][v, u]))]))
    summary, results = _run_trials(plan, scenario=scenario, scenario_path=scenario_path,
                                   workers=workers, progress=progress)
    n = len(entries[:scenes])
    summary.update({"weights": str(weights), "scenes": n, "offered": offered,
                    "seal_curvature_margin": detector.seal_curvature_margin,
                    "seal_lip_gap_margin": detector.seal_lip_gap_margin,
                    "first_candidate_success": sum(r.success for r in results) / max(n, 1),
                    "first_candidate_label_positive": sum(r.positive for r in results)
                    / max(n, 1)})
    return summary, results


def _dataset(data: Path, scenario_path) -> tuple[list[dict], Scenario, str | Path]:
    """(the index's scene entries, the scenario, its path) of a dataset directory."""
    index_path = data / "index.json"
    if not index_path.is_file():
        raise PerceptionError("expected a dataset directory with an index.json",
                              path=str(index_path))
    try:
        index = json.loads(index_path.read_text())
        entries = index["scenes"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as error:
        raise PerceptionError(f"not a dataset index ({error})", path=str(index_path)) from None
    if not entries:
        raise PerceptionError("expected at least one scene", path=str(index_path), key="scenes")
    if scenario_path is None:
        snapshot = data / SCENARIO_SNAPSHOT
        scenario_path = snapshot if snapshot.is_file() else index.get("scenario")
    return entries, load_scenario(scenario_path), scenario_path


def _run_trials(plan: list[tuple[str, list[tuple[int, int, bool]]]], *, scenario: Scenario,
                scenario_path, workers: int, progress: bool) -> tuple[dict, list[TrialResult]]:
    """Runs the planned trials (here or in ``workers`` processes); (summary, trials)."""
    start = time.perf_counter()
    results: list[TrialResult] = []
    total = sum(len(pixels) for _, pixels in plan)

    def report(part: list[TrialResult]) -> None:
        results.extend(part)
        if progress:
            rates = agreement(results)
            print(f"trials {len(results)}/{total}  agreement {rates['agreement']:.3f}",
                  file=sys.stderr, flush=True)

    if workers == 1:
        for file, pixels in plan:
            report(check_scene(scenario, read_scene(file), file=file, pixels=pixels))
    else:
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"),
                                 initializer=_init_worker, initargs=(str(scenario_path),)) as pool:
            for part in pool.map(_check_job, plan):
                report(part)
    summary = agreement(results)
    summary["families"] = {family: {**agreement([r for r in results if r.family == family]),
                                    "success_rate": float(np.mean([r.success for r in results
                                                                   if r.family == family]))}
                           for family in sorted({r.family for r in results})}
    summary.update({"trials": len(results),
                    "wall_s": round(time.perf_counter() - start, 1),
                    "s_per_trial": round(float(np.mean([r.seconds for r in results])), 3)
                    if results else None})
    return summary, results


_WORKER_SCENARIO: Scenario | None = None


def _init_worker(scenario_path: str) -> None:
    global _WORKER_SCENARIO
    _WORKER_SCENARIO = load_scenario(scenario_path)


def _check_job(job: tuple[str, list[tuple[int, int, bool]]]) -> list[TrialResult]:
    file, pixels = job
    assert _WORKER_SCENARIO is not None
    return check_scene(_WORKER_SCENARIO, read_scene(file), file=file, pixels=pixels)


@cli_entry
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m station.datagen.label_check",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--data", required=True, help="dataset directory (index.json)")
    parser.add_argument("--samples", type=int, default=200,
                        help="pixels to try, half positive, half negative (default 200)")
    parser.add_argument("--seed", type=int, default=0, help="sampling seed (default 0)")
    parser.add_argument("--scenario", help="scenario file (default: DIR/scenario.yaml, else "
                        "the one index.json names)")
    parser.add_argument("--workers", type=int, default=1, help="parallel processes")
    parser.add_argument("--out", help="write the summary and every trial to this JSON file")
    parser.add_argument("--weights", help="try each scene's first candidate from these U-net "
                        "weights instead of sampled pixels")
    parser.add_argument("--scenes", type=int, help="with --weights: the first N scenes "
                        "(default: all)")
    parser.add_argument("--seal-curvature-margin", type=float,
                        help="with --weights: the seal check at this detector."
                             "seal_curvature_margin (default: the scenario's)")
    parser.add_argument("--seal-lip-gap-margin", type=float,
                        help="with --weights: and at this detector.seal_lip_gap_margin "
                             "(default: the scenario's)")
    args = parser.parse_args(argv)
    margins = {}
    for key, value in (("seal_curvature_margin", args.seal_curvature_margin),
                       ("seal_lip_gap_margin", args.seal_lip_gap_margin)):
        if value is not None and not value >= 0:
            raise PerceptionError(f"expected >= 0, got {value}",
                                  key="--" + key.replace("_", "-"))
        if value is not None:
            margins[key] = value
    if args.workers < 1:
        raise PerceptionError(f"expected at least 1 worker, got {args.workers}",
                              key="--workers")
    if args.scenes is not None and args.scenes < 1:
        raise PerceptionError(f"expected at least 1 scene, got {args.scenes}", key="--scenes")
    if args.weights:
        summary, results = check_first_candidates(
            args.data, weights=args.weights, scenario_path=args.scenario,
            workers=args.workers, scenes=args.scenes,
            margins=margins, progress=True)
    else:
        summary, results = check_dataset(args.data, samples=args.samples, seed=args.seed,
                                         scenario_path=args.scenario, workers=args.workers,
                                         progress=True)
    if args.out:
        report = {"summary": summary, "trials": [asdict(r) for r in results]}
        write_text(Path(args.out), json.dumps(report, indent=1) + "\n")
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
