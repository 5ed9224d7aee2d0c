"""Tests for perception.detector.SuctionPointDetector, alone: FixValue inputs, Eval outputs."""

import numpy as np
import pytest
import torch
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.sensors import CameraInfo, ImageDepth32F, ImageRgba8U

from perception.bench_detector import (
    WORKSPACE_MAX_W,
    WORKSPACE_MIN_W,
    make_red_threshold_model,
    render_discs,
    synthetic_camera,
)
from perception.candidates import SuctionCandidate
from perception.detector import SuctionPointDetector
from perception.encoding import PerceptionError
from perception.unet import SuctionUNet, save_weights

DISC = (0.04, -0.03, 0.06, 0.035)  # x, y, top z, radius (m)
CUP_RADIUS = 0.01


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    """A hand-set rgbpoints network: sigmoid(8 (R - 0.55)), highest where reddest."""
    path = tmp_path_factory.mktemp("weights") / "red.pt"
    save_weights(make_red_threshold_model(6, gain=8.0), path, mode="rgbpoints")
    return path


def _frame(tilt_rad: float = 0.15):
    """(rgb, depth, K, X_WC): one disc on a grey floor, camera tilted.

    The disc is reddest (R = 255) at its centre, fading to R = 153 at its rim.
    """
    K, X_WC = synthetic_camera(tilt_rad=tilt_rad)
    depth, label = render_discs([DISC], K=K, X_WC=X_WC, width=640, height=480)
    u, v = np.meshgrid(np.arange(640.0), np.arange(480.0))
    p_C = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T * depth[..., None]
    p_W = p_C @ X_WC[:3, :3].T + X_WC[:3, 3]
    r = np.hypot(p_W[..., 0] - DISC[0], p_W[..., 1] - DISC[1]) / DISC[3]
    rgb = np.full((480, 640, 3), 90, np.uint8)
    on = label == 0
    rgb[on, 0] = np.clip(255 * (1 - 0.4 * r[on]), 0, 255).astype(np.uint8)
    rgb[on, 1:] = 40
    return rgb, depth, K, X_WC


def _detector(weights, K, **kwargs) -> SuctionPointDetector:
    return SuctionPointDetector(weights_path=weights, K=K, workspace_min_W=WORKSPACE_MIN_W,
                                workspace_max_W=WORKSPACE_MAX_W, cup_radius_m=CUP_RADIUS,
                                **kwargs)


def _fix(detector, context, rgb, depth, X_WC) -> None:
    color = ImageRgba8U(rgb.shape[1], rgb.shape[0])
    color.mutable_data[:, :, :3] = rgb
    color.mutable_data[:, :, 3] = 255
    image = ImageDepth32F(depth.shape[1], depth.shape[0])
    image.mutable_data[:, :, 0] = depth
    detector.color_image_input_port().FixValue(context, color)
    detector.depth_image_input_port().FixValue(context, image)
    detector.X_WC_input_port().FixValue(context, RigidTransform(X_WC))


def _assert_on_disc(candidate: SuctionCandidate) -> None:
    r = np.hypot(candidate.p_W[0] - DISC[0], candidate.p_W[1] - DISC[1])
    assert r < DISC[3]
    assert candidate.p_W[2] == pytest.approx(DISC[2], abs=2e-3)


def test_ports_and_docstring(weights):
    rgb, depth, K, X_WC = _frame()
    detector = _detector(weights, K)
    names_in = [detector.get_input_port(i).get_name() for i in range(detector.num_input_ports())]
    names_out = [detector.get_output_port(i).get_name()
                 for i in range(detector.num_output_ports())]
    assert names_in == ["color_image", "depth_image", "X_WC"]
    assert names_out == ["candidates", "probability_map"]
    assert ".. pydrake_system::" in SuctionPointDetector.__doc__
    for name in names_in + names_out:
        assert f"- {name}" in SuctionPointDetector.__doc__
    assert detector.mode == "rgbpoints"


def test_candidates_are_on_the_disc_in_the_world_frame(weights):
    rgb, depth, K, X_WC = _frame()
    # min_score leaves out the disc's rim, where the network (max-pooled) also fires.
    detector = _detector(weights, K, top_k=3, nms_radius_m=0.02, min_score=0.8)
    context = detector.CreateDefaultContext()
    _fix(detector, context, rgb, depth, X_WC)
    candidates = detector.candidates_output_port().Eval(context)
    assert 1 <= len(candidates) <= 3
    assert all(isinstance(c, SuctionCandidate) for c in candidates)
    best = candidates[0]
    _assert_on_disc(best)
    # The reddest pixel is the centre: one 64x64 grid pixel is about 5 mm here.
    assert np.hypot(best.p_W[0] - DISC[0], best.p_W[1] - DISC[1]) < 0.006
    for c in candidates:
        _assert_on_disc(c)
        assert np.dot(c.n_W, [0, 0, 1]) > 0.999  # flat top, normal up (toward the camera)
        u, v = c.pixel
        assert rgb[v, u, 0] > 153 and rgb[v, u, 1] == 40  # the pixel it came from is on the disc
        assert c.score >= 0.8
    for i, a in enumerate(candidates):
        for b in candidates[i + 1:]:
            assert np.linalg.norm(a.p_W - b.p_W) >= 0.02
    image = detector.probability_map_output_port().Eval(context)
    assert image.data.shape == (480, 640, 4)
    assert np.all(image.data[:5, :5, :3] == 90)  # outside the crop: the colour image
    assert np.any(image.data[200:280, 280:360, :3] != rgb[200:280, 280:360])


def test_a_frame_with_nothing_at_min_score_offers_its_best_from_the_fallback(weights):
    rgb, depth, K, X_WC = _frame()
    # The network peaks at sigmoid(8 x 0.45) = 0.97 on the disc: nothing reaches 0.99.
    strict = _detector(weights, K, min_score=0.99)
    context = strict.CreateDefaultContext()
    _fix(strict, context, rgb, depth, X_WC)
    assert strict.candidates_output_port().Eval(context) == []
    fallback = _detector(weights, K, top_k=3, min_score=0.99, fallback_min_score=0.8)
    context = fallback.CreateDefaultContext()
    _fix(fallback, context, rgb, depth, X_WC)
    candidates = fallback.candidates_output_port().Eval(context)
    assert candidates and all(0.8 <= c.score < 0.99 for c in candidates)
    for c in candidates:
        _assert_on_disc(c)
    # Where min_score is reached, the fallback adds nothing below it.
    both = _detector(weights, K, top_k=5, min_score=0.8, fallback_min_score=0.0)
    context = both.CreateDefaultContext()
    _fix(both, context, rgb, depth, X_WC)
    assert all(c.score >= 0.8 for c in both.candidates_output_port().Eval(context))
    # A fallback above min_score is not used.
    higher = _detector(weights, K, min_score=0.99, fallback_min_score=0.995)
    context = higher.CreateDefaultContext()
    _fix(higher, context, rgb, depth, X_WC)
    assert higher.candidates_output_port().Eval(context) == []
    with pytest.raises(ValueError, match="fallback_min_score"):
        _detector(weights, K, min_score=0.3, fallback_min_score=1.5)


def test_faces_steeper_than_max_tilt_are_not_offered(weights):
    rgb, depth, K, X_WC = _frame()
    # The same frame in a world V turned 60 degrees about x through the disc's centre: the
    # disc's top (and the floor) lean 60 degrees off V's z.
    centre = np.array(DISC[:3])
    X_VW = (RigidTransform(RotationMatrix.MakeXRotation(np.radians(60)), centre)
            @ RigidTransform(-centre))
    X_VC = (X_VW @ RigidTransform(X_WC)).GetAsMatrix4()

    def offered(max_tilt_deg):
        detector = SuctionPointDetector(
            weights_path=weights, K=K, workspace_min_W=centre - 0.2,
            workspace_max_W=centre + 0.2, cup_radius_m=CUP_RADIUS, min_score=0.8,
            max_mm_per_pixel=None, max_tilt_deg=max_tilt_deg)
        assert detector.max_tilt_deg == max_tilt_deg
        context = detector.CreateDefaultContext()
        _fix(detector, context, rgb, depth, X_VC)
        return detector.candidates_output_port().Eval(context)

    leaning = offered(None)
    assert leaning and all(np.degrees(np.arccos(c.n_W[2])) == pytest.approx(60, abs=1)
                           for c in leaning)
    assert len(offered(65)) == len(leaning)
    assert offered(50) == []
    # 0 is a scenario's valid planner.max_tilt_deg (level faces only); past 90 is not.
    assert offered(0) == []
    with pytest.raises(ValueError, match="max_tilt_deg"):
        offered(91)


def test_inference_runs_once_per_frame(weights):
    rgb, depth, K, X_WC = _frame()
    detector = _detector(weights, K)
    context = detector.CreateDefaultContext()
    _fix(detector, context, rgb, depth, X_WC)
    assert detector.num_inferences == 0  # nothing runs until an output is evaluated
    first = detector.candidates_output_port().Eval(context)
    detector.probability_map_output_port().Eval(context)
    detector.candidates_output_port().Eval(context)
    assert detector.num_inferences == 1  # both outputs share one cached inference
    context.SetTime(3.0)
    detector.candidates_output_port().Eval(context)
    detector.probability_map_output_port().Eval(context)
    assert detector.num_inferences == 1  # time does not invalidate it
    _fix(detector, context, rgb, depth + 0.001, X_WC)
    second = detector.candidates_output_port().Eval(context)
    assert detector.num_inferences == 2
    assert second[0].p_W[2] == pytest.approx(first[0].p_W[2] - 0.001 * np.cos(0.15), abs=3e-4)


def test_nan_inf_and_zero_depth(weights):
    rgb, depth, K, X_WC = _frame()
    depth = depth.copy()
    rng = np.random.default_rng(0)
    depth[rng.random(depth.shape) < 0.05] = 0.0
    depth[rng.random(depth.shape) < 0.05] = np.nan
    depth[rng.random(depth.shape) < 0.05] = np.inf
    depth[:40] = np.nan
    detector = _detector(weights, K, min_score=0.8)
    context = detector.CreateDefaultContext()
    _fix(detector, context, rgb, depth, X_WC)
    candidates = detector.candidates_output_port().Eval(context)
    assert candidates
    for c in candidates:
        assert np.all(np.isfinite(c.p_W)) and np.all(np.isfinite(c.n_W))
        _assert_on_disc(c)
        assert np.dot(c.n_W, [0, 0, 1]) > 0.99
    _fix(detector, context, rgb, np.zeros_like(depth), X_WC)
    assert detector.candidates_output_port().Eval(context) == []
    assert detector.probability_map_output_port().Eval(context).data.shape == (480, 640, 4)


def test_intrinsics_from_camera_info(weights):
    info = CameraInfo(640, 480, 500.0, 500.0, 319.5, 239.5)
    rgb, depth, K, X_WC = _frame()
    detector = SuctionPointDetector(weights_path=weights, intrinsics=info,
                                    workspace_min_W=WORKSPACE_MIN_W,
                                    workspace_max_W=WORKSPACE_MAX_W, cup_radius_m=CUP_RADIUS)
    context = detector.CreateDefaultContext()
    _fix(detector, context, rgb, depth, X_WC)
    _assert_on_disc(detector.candidates_output_port().Eval(context)[0])
    with pytest.raises(ValueError, match="exactly one of K or intrinsics"):
        SuctionPointDetector(weights_path=weights, K=K, intrinsics=info,
                             workspace_min_W=WORKSPACE_MIN_W, workspace_max_W=WORKSPACE_MAX_W,
                             cup_radius_m=CUP_RADIUS)


def _raises_one_line(path, K, match, **kwargs) -> None:
    with pytest.raises(PerceptionError, match=match) as error:
        _detector(path, K, **kwargs)
    assert isinstance(error.value, ValueError)
    assert str(path) in str(error.value) and "\n" not in str(error.value)


def test_bad_weights_files(weights, tmp_path):
    _, _, K, _ = _frame()
    _raises_one_line(tmp_path / "missing.pt", K, "not found")
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(weights.read_bytes()[:1000])
    _raises_one_line(corrupt, K, "cannot read weights")
    wrong_shape = tmp_path / "shape.pt"
    payload = torch.load(weights, weights_only=True)
    torch.save({**payload, "width": 0.5}, wrong_shape)
    _raises_one_line(wrong_shape, K, "shape")
    wrong_keys = tmp_path / "keys.pt"
    torch.save({**payload, "state_dict": {"fc.weight": torch.zeros(2)}}, wrong_keys)
    _raises_one_line(wrong_keys, K, "missing")
    wrong_mode = tmp_path / "mode.pt"
    save_weights(SuctionUNet(3, width=0.25), wrong_mode, mode="rgb")
    _raises_one_line(wrong_mode, K, "expected weights for mode 'rgbpoints'", mode="rgbpoints")
    inconsistent = tmp_path / "channels.pt"
    torch.save({**payload, "mode": "rgbd"}, inconsistent)
    _raises_one_line(inconsistent, K, "needs 4 input channels")


def _simulate_captures(detector, rgb, depth, X_WC, *, capture_times):
    """Simulates a diagram of the detector alone, evaluating candidates at the given
    times (as the supervisor does at capture); returns the logged frames' times."""
    from pydrake.systems.analysis import Simulator

    simulator = Simulator(detector)
    context = simulator.get_mutable_context()
    _fix(detector, context, rgb, depth, X_WC)
    simulator.Initialize()
    for t in capture_times:
        simulator.AdvanceTo(t)
        # A new frame: the camera would see the scene move; here the pose changes slightly.
        X = X_WC.copy()
        X[0, 3] += 1e-4 * t
        detector.X_WC_input_port().FixValue(context, RigidTransform(X))
        detector.candidates_output_port().Eval(context)
    simulator.AdvanceTo(capture_times[-1] + 0.1)
    return [c.time_s for c in detector.captures(context)], detector.captures(context)


def test_captures_are_logged_in_the_context_once_each(weights):
    rgb, depth, K, X_WC = _frame()
    detector = _detector(weights, K, capture_log_period_s=0.01)
    times, captures = _simulate_captures(detector, rgb, depth, X_WC,
                                         capture_times=[0.2, 0.5, 0.9])
    assert times == pytest.approx([0.2, 0.5, 0.9])
    assert all(c.rgb.shape == (480, 640, 3) and c.prob.shape == (64, 64) for c in captures)
    assert all(c.candidates for c in captures)
    # Logging never ran the network: one inference per capture.
    assert detector.num_inferences == 3


def test_a_fresh_context_gives_the_same_captures_not_doubled(weights):
    rgb, depth, K, X_WC = _frame()
    detector = _detector(weights, K, capture_log_period_s=0.01)
    first, _ = _simulate_captures(detector, rgb, depth, X_WC, capture_times=[0.2, 0.5])
    second, _ = _simulate_captures(detector, rgb, depth, X_WC, capture_times=[0.2, 0.5])
    assert first == second == pytest.approx([0.2, 0.5])


def test_no_log_without_a_period(weights):
    rgb, depth, K, X_WC = _frame()
    detector = _detector(weights, K)
    context = detector.CreateDefaultContext()
    _fix(detector, context, rgb, depth, X_WC)
    detector.candidates_output_port().Eval(context)
    assert detector.captures(context) == []


def test_a_workspace_too_large_for_one_crop_is_seen_in_tiles(weights):
    rgb, depth, K, X_WC = _frame(tilt_rad=0.0)
    wide = dict(workspace_min_W=np.array([-0.42, -0.31, -0.01]),
                workspace_max_W=np.array([0.42, 0.31, 0.1]), cup_radius_m=CUP_RADIUS)
    results = {}
    for name, limit in (("tiled", 5.0), ("one crop", None)):
        detector = SuctionPointDetector(weights_path=weights, K=K, max_mm_per_pixel=limit,
                                        **wide)
        context = detector.CreateDefaultContext()
        _fix(detector, context, rgb, depth, X_WC)
        results[name] = detector.eval_result(context)
        assert detector.num_inferences == 1  # every tile in one batch
    tiled, whole = results["tiled"], results["one crop"]
    assert len(tiled.tile_maps()) >= 2 and len(whole.tile_maps()) == 1
    assert tiled.candidates
    _assert_on_disc(tiled.candidates[0])
    # The default workspace of these tests is one crop, as every shipped scenario's tote.
    detector = _detector(weights, K)
    context = detector.CreateDefaultContext()
    _fix(detector, context, rgb, depth, X_WC)
    assert len(detector.eval_result(context).tile_maps()) == 1
    with pytest.raises(ValueError, match="max_mm_per_pixel"):
        _detector(weights, K, max_mm_per_pixel=0.0)


def test_an_empty_capture_keeps_candidates_off_what_it_shows(weights):
    rgb, depth, K, X_WC = _frame()
    floor, _ = render_discs([], K=K, X_WC=X_WC, width=640, height=480)
    found = {}
    for name, empty in (("floor", floor), ("disc too", depth)):
        detector = _detector(weights, K, empty_depth_m=empty)
        context = detector.CreateDefaultContext()
        _fix(detector, context, rgb, depth, X_WC)
        found[name] = detector.candidates_output_port().Eval(context)
    assert found["floor"]  # the disc differs from the empty floor: offered
    _assert_on_disc(found["floor"][0])
    assert found["disc too"] == []  # the "empty" capture shows the disc: never offered
    with pytest.raises(ValueError, match="empty capture"):
        _detector(weights, K, empty_depth_m=floor[:100])
