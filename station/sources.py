"""The suction candidate sources: their config section, its checks, and their wiring.

``detector.source`` picks one of :data:`DETECTOR_SOURCES`: the ground-truth
``oracle``, the paper's ``unet`` on the camera's colour and depth, or the
depth-only ``heuristic`` baseline. This is the one list of sources that the
scenario, the CLIs and the wiring share.
"""

from dataclasses import dataclass
from pathlib import Path

from pydrake.systems.framework import DiagramBuilder, OutputPort

from perception.detector import SuctionPointDetector
from perception.encoding import MODES
from perception.heuristic import HeuristicDetector
from perception.inference import PRECISIONS, resolve_precision
from perception.seal_check import (
    BOUND_SIGMAS,
    CURVATURE_MARGIN,
    CURVATURE_PATCH,
    LIP_GAP_MARGIN,
    SealCheck,
    gripper_seal_check,
)
from perception.shipped import DEFAULT_MODE, shipped_weights_path
from perception.tiling import MAX_MM_PER_PIXEL
from station.bins import bin_region, workspace_box
from station.checks import ConfigProblem, at_least_one, one_of
from station.oracle import OracleCandidates

DETECTOR_SOURCES = ("oracle", "unet", "heuristic")
MAX_TOP_K = 100  # candidates per capture
# Each camera-based source's lowest candidate score, where detector.min_score is None.
MIN_SCORE = {"unet": 0.3, "heuristic": 0.05}


@dataclass
class DetectorConfig:
    """Where the supervisor's suction candidates come from."""

    # "oracle": ground truth (the upward, sealable, exposed faces of the objects);
    # "unet": the paper's U-net on the camera's colour and depth; "heuristic": depth
    # only, flat upward-facing high surfaces (the normal-variance baseline).
    source: str = "unet"
    # U-net input: rgbpoints (the paper's RGB-Points, the shipped default),
    # rgbpoints_curvature (RGB-Points and the surface's curvature, shipped too), or the
    # paper's rgb or rgbd (weights of your own).
    mode: str = DEFAULT_MODE
    # U-net weights; empty means the shipped perception/weights/<mode>.pt.
    weights: str = ""
    top_k: int = 5
    nms_radius_m: float = 0.03
    # Candidates scoring below this (on the Gaussian-smoothed map) are not offered.
    # None: the source's own, MIN_SCORE: 0.3 for the U-net, whose map is a probability
    # (closed loop on mixed, seeds 0-19, its picks scored under 0.3 succeeded 3 of 13
    # times, 0.3-0.5 5 of 10, 0.5-0.7 7 of 9), and 0.05 for the heuristic, whose score
    # ranks surfaces (flat, upward, high) rather than giving odds.
    min_score: float | None = None
    # U-net only: a capture with no candidate scoring min_score offers its best scoring
    # at least this instead, where it is lower (seal-checked as ever), so that the last
    # objects of a tote, on which the map is faint, are tried rather than the episode
    # ending with them; None: none below min_score.
    fallback_min_score: float | None = None
    # Skip candidates whose cup footprint, seen in the depth image, is not a surface the
    # lip can seal on (an edge, a thin side, a gap, an obstruction, or a curve tighter
    # than suction.min_radius_of_curvature_factor cup radii).
    seal_check: bool = True
    # Largest distance (m) of the surface under the footprint from the candidate's
    # tangent plane: the lip's compliance plus the depth noise.
    seal_tolerance_m: float = 0.003
    # Share of the footprint (where it has depth) that must lie on the plane.
    seal_min_on_plane: float = 0.9
    # The footprint's radius of curvature, fitted to the depth, must be at least this
    # multiple of the gripper's limit (suction.min_radius_of_curvature_factor cup radii):
    # the test that skips thin cylinders and capsules lying down. Fitted over 2 cup radii
    # the radius scatters by under 1% under the station camera's noise at 0.57 m, and
    # seal_bound_sigmas guards the scatter, so the default holds the limit itself: no
    # lying cylinder of 18-19.5 mm passes, a 20.5 mm one in 93% of frames (python -m
    # perception.seal_scatter --shape cylinder). 0 turns the test off.
    seal_curvature_margin: float = CURVATURE_MARGIN
    # The gap the gripper's rim test would find under the lip, predicted from the two
    # fitted curvatures, must be at most suction.max_rim_gap over this: the test that
    # skips balls (a ball sags under the lip in every direction: a 2 mm gap is a 23.4 mm
    # ball but a 16 mm cylinder). 0 turns the test off.
    seal_lip_gap_margin: float = LIP_GAP_MARGIN
    # The disc the curvature is fitted over, in cup radii (>= 1). Wider than the lip, the
    # surface falls further from the plane, so the fit scatters less.
    seal_curvature_patch: float = CURVATURE_PATCH
    # The fitted curvatures, this many of the fit's standard errors tighter, must still
    # pass the gripper's own curvature limit and rim gap (no margins): the detector tries
    # many footprints a frame, and on an object just under the limit the fit's scatter
    # lets one through now and then, mostly in far or noisy views (python -m
    # perception.seal_scatter --bound-sigmas 0). 0 turns these tests off.
    seal_bound_sigmas: float = BOUND_SIGMAS
    # U-net inference precision: auto (bfloat16 where the CPU has AVX-512 BF16 / AMX,
    # else float32), float32 or bfloat16.
    precision: str = "auto"
    # A workspace whose one 128x128 crop would span more than this many millimetres per
    # input pixel (a tote larger than the training totes) is seen in overlapping tiles at
    # the training scale (perception.tiling); 0: always one crop.
    max_mm_per_pixel: float = MAX_MM_PER_PIXEL


def detector_weights_path(detector: DetectorConfig, scenario_path: str = "") -> Path:
    """The U-net weights file: the configured one (relative to the scenario file, then to
    the working directory), or the shipped one for the mode."""
    if not detector.weights:
        return shipped_weights_path(detector.mode)
    weights = Path(detector.weights)
    if not weights.is_absolute() and scenario_path and not weights.is_file():
        beside = Path(scenario_path).parent / weights
        if beside.is_file():
            return beside
    return weights


def check_detector_config(detector: DetectorConfig, *, scenario_path: str = "") -> None:
    """Raises ConfigProblem naming the first impossible detector value."""
    one_of("source", detector.source, DETECTOR_SOURCES)
    one_of("mode", detector.mode, tuple(MODES))
    at_least_one("top_k", detector.top_k)
    one_of("precision", detector.precision, PRECISIONS)
    try:
        resolve_precision(detector.precision)
    except ValueError as error:
        raise ConfigProblem("precision", str(error)) from None
    if detector.top_k > MAX_TOP_K:
        raise ConfigProblem("top_k", f"expected at most {MAX_TOP_K} (more candidates than a "
                            f"capture can hold apart), got {detector.top_k}")
    if detector.nms_radius_m < 0 or not 0 <= min_score_of(detector) <= 1:
        raise ConfigProblem("min_score", "expected nms_radius_m >= 0 and min_score in 0..1")
    if detector.fallback_min_score is not None and not 0 <= detector.fallback_min_score <= 1:
        raise ConfigProblem("fallback_min_score", f"expected null or 0..1, got "
                            f"{detector.fallback_min_score}")
    if not detector.seal_tolerance_m > 0:
        raise ConfigProblem("seal_tolerance_m", f"expected > 0 (m), got "
                            f"{detector.seal_tolerance_m}")
    if not 0 < detector.seal_min_on_plane <= 1:
        raise ConfigProblem("seal_min_on_plane", f"expected in (0, 1], got "
                            f"{detector.seal_min_on_plane}")
    if not detector.seal_curvature_margin >= 0:
        raise ConfigProblem("seal_curvature_margin", f"expected >= 0 (0: no curvature test), "
                            f"got {detector.seal_curvature_margin}")
    if not detector.seal_lip_gap_margin >= 0:
        raise ConfigProblem("seal_lip_gap_margin", f"expected >= 0 (0: no lip-gap test), "
                            f"got {detector.seal_lip_gap_margin}")
    if not detector.seal_bound_sigmas >= 0:
        raise ConfigProblem("seal_bound_sigmas", f"expected >= 0 (standard errors; 0: no "
                            f"bound tests), got {detector.seal_bound_sigmas}")
    if not detector.max_mm_per_pixel >= 0:
        raise ConfigProblem("max_mm_per_pixel", f"expected >= 0 (0: one crop), got "
                            f"{detector.max_mm_per_pixel}")
    if not detector.seal_curvature_patch >= 1:
        raise ConfigProblem("seal_curvature_patch", f"expected >= 1 (cup radii), got "
                            f"{detector.seal_curvature_patch}")
    weights = detector_weights_path(detector, scenario_path)
    if detector.source == "unet" and not weights.is_file():
        raise ConfigProblem("weights", f"weights file not found: {weights} (expected a file "
                            "written by python -m perception.train)")


def add_candidate_source(builder: DiagramBuilder, station, scenario) -> OutputPort:
    """Adds the scenario's candidate source on the station; returns its candidates port."""
    source = scenario.detector.source
    if source == "oracle":
        return _add_oracle(builder, station, scenario).candidates_output_port()
    if source == "unet":
        return _add_unet(builder, station, scenario).candidates_output_port()
    if source == "heuristic":
        return _add_heuristic(builder, station, scenario).candidates_output_port()
    raise ConfigProblem("source", f"expected one of: {', '.join(DETECTOR_SOURCES)}, "
                        f"got {source!r}")


def _oracle(station, scenario) -> OracleCandidates:
    return OracleCandidates(
        station.plant(), bodies=station.handles.object_bodies, suction=scenario.suction,
        region=bin_region(scenario.bin), max_tilt_deg=approach_max_tilt_deg(scenario.planner))


def approach_max_tilt_deg(planner) -> float | None:
    """The steepest face (deg off up) the planner approaches along its normal, or None
    where it approaches every face vertically. Every source offers no steeper face: the
    planner would refuse it ('too_steep'), and the capture would be a failed attempt."""
    return None if planner.approach == "vertical" else float(planner.max_tilt_deg)


def sealable_objects(station, station_context, scenario) -> set[int]:
    """Body indices of the objects with a face the cup can seal on from the planner's
    approaches (by the oracle's seal test, blocked or not), in this station context."""
    query = station.GetOutputPort("query_object").Eval(station_context)
    poses = station.GetOutputPort("plant.body_poses").Eval(station_context)
    return _oracle(station, scenario).sealable_bodies(query, poses)


def offered_objects(station, station_context, scenario) -> set[int]:
    """Body indices of the objects the oracle offers a candidate on in this station
    context (a sealable, exposed face in the tote with a clear approach): at the end of
    a run, the objects left that a perfect detector could still have picked."""
    query = station.GetOutputPort("query_object").Eval(station_context)
    poses = station.GetOutputPort("plant.body_poses").Eval(station_context)
    return _oracle(station, scenario).offered_bodies(query, poses)


def _add_oracle(builder: DiagramBuilder, station, scenario) -> OracleCandidates:
    """The ground-truth source: sealable, exposed faces of the objects."""
    oracle = builder.AddSystem(_oracle(station, scenario))
    oracle.set_name("oracle_candidates")
    builder.Connect(station.GetOutputPort("query_object"), oracle.query_object_input_port())
    builder.Connect(station.GetOutputPort("plant.body_poses"), oracle.body_poses_input_port())
    return oracle


def min_score_of(detector: DetectorConfig) -> float:
    """The lowest score a candidate may have: the configured one, else the source's."""
    if detector.min_score is not None:
        return float(detector.min_score)
    return MIN_SCORE.get(detector.source, 0.0)


def _camera_settings(scenario) -> dict:
    """What every camera-based source shares: intrinsics, the workspace box, the cup,
    the detector section's selection settings and the planner's steepest face."""
    color_camera, _ = scenario.camera.config.MakeCameras()
    workspace_min, workspace_max = workspace_box(scenario.bin)
    config = scenario.detector
    return {"K": color_camera.core().intrinsics().intrinsic_matrix(),
            "workspace_min_W": workspace_min, "workspace_max_W": workspace_max,
            "cup_radius_m": scenario.suction.cup_diameter / 2, "top_k": config.top_k,
            "nms_radius_m": config.nms_radius_m, "min_score": min_score_of(config),
            "seal_check": seal_check_of(config, scenario.suction),
            "max_tilt_deg": approach_max_tilt_deg(scenario.planner)}


def seal_check_of(config: DetectorConfig, suction) -> SealCheck | None:
    """The footprint check the detector section asks for (None when it is off), with the
    gripper's own curvature limit times seal_curvature_margin, and its rim test's gap
    (suction.max_rim_gap over suction.rim_samples lip points) over seal_lip_gap_margin."""
    if not config.seal_check:
        return None
    return gripper_seal_check(config.seal_curvature_margin, config.seal_lip_gap_margin,
                              cup_radius_m=suction.cup_diameter / 2,
                              max_rim_gap_m=suction.max_rim_gap,
                              curvature_factor=suction.min_radius_of_curvature_factor,
                              lip_samples=suction.rim_samples,
                              tolerance_m=config.seal_tolerance_m,
                              min_on_plane=config.seal_min_on_plane,
                              curvature_patch=config.seal_curvature_patch,
                              bound_sigmas=config.seal_bound_sigmas)


def _add_heuristic(builder: DiagramBuilder, station, scenario) -> HeuristicDetector:
    """The depth-only baseline on the station's camera."""
    detector = builder.AddSystem(HeuristicDetector(
        **_camera_settings(scenario), max_angle_deg=scenario.suction.max_seal_angle_deg))
    detector.set_name("heuristic_detector")
    builder.Connect(station.GetOutputPort("camera.depth_image"), detector.depth_image_input_port())
    builder.Connect(station.GetOutputPort("camera.X_WC"), detector.X_WC_input_port())
    return detector


def _add_unet(builder: DiagramBuilder, station, scenario) -> SuctionPointDetector:
    """The U-net detector on the station's camera, over the same workspace box as its data."""
    detector = builder.AddSystem(SuctionPointDetector(
        **_camera_settings(scenario), weights_path=detector_weights_path(scenario.detector),
        mode=scenario.detector.mode,
        capture_log_period_s=scenario.planner.update_period_s,
        precision=scenario.detector.precision,
        max_mm_per_pixel=scenario.detector.max_mm_per_pixel or None,
        fallback_min_score=scenario.detector.fallback_min_score))
    detector.set_name("suction_point_detector")
    builder.Connect(station.GetOutputPort("camera.rgb_image"), detector.color_image_input_port())
    builder.Connect(station.GetOutputPort("camera.depth_image"), detector.depth_image_input_port())
    builder.Connect(station.GetOutputPort("camera.X_WC"), detector.X_WC_input_port())
    return detector
