"""HeuristicDetector alone: on synthetic depth, the flat high disc beats the floor and a slope."""

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.systems.sensors import ImageDepth32F

from perception.heuristic import HeuristicDetector

W, H = 320, 240
K = np.array([[277.0, 0, W / 2 - 0.5], [0, 277.0, H / 2 - 0.5], [0, 0, 1]])
X_WC = RigidTransform(RollPitchYaw(np.pi, 0, 0), [0.0, 0.0, 0.6])  # Looking straight down.
WORKSPACE = (np.array([-0.15, -0.15, 0.0]), np.array([0.15, 0.15, 0.2]))


def _depth(disc_centre=(0.05, 0.02), disc_radius=0.03, disc_height=0.08) -> np.ndarray:
    """Depth of a floor at z=0 with a flat disc on a post and a 40-degree ramp."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    x_c = (u - K[0, 2]) / K[0, 0]
    y_c = (v - K[1, 2]) / K[1, 1]
    # Camera axes: x_C = x_W, y_C = -y_W, z_C = -z_W; a point at height h is 0.6 - h away.
    depth = np.full((H, W), 0.6)
    ramp = (x_c * 0.6 < -0.03)  # A steep slope on the left side.
    depth = np.where(ramp, 0.6 - np.tan(np.radians(40)) * (-0.03 - x_c * 0.6), depth)
    x_w, y_w = x_c * (0.6 - disc_height), -y_c * (0.6 - disc_height)
    on_disc = np.hypot(x_w - disc_centre[0], y_w - disc_centre[1]) < disc_radius
    depth = np.where(on_disc, 0.6 - disc_height, depth)
    noisy = depth + np.random.default_rng(0).normal(0, 0.0007, depth.shape)
    return noisy.astype(np.float32)


def _candidates(depth: np.ndarray):
    detector = HeuristicDetector(K=K, workspace_min_W=WORKSPACE[0], workspace_max_W=WORKSPACE[1],
                                 cup_radius_m=0.01)
    context = detector.CreateDefaultContext()
    image = ImageDepth32F(W, H)
    image.mutable_data[:, :, 0] = depth
    detector.depth_image_input_port().FixValue(context, image)
    detector.X_WC_input_port().FixValue(context, X_WC)
    return detector.candidates_output_port().Eval(context)


def test_best_candidate_is_on_the_high_flat_disc():
    candidates = _candidates(_depth())
    assert candidates
    best = candidates[0]
    assert np.hypot(best.p_W[0] - 0.05, best.p_W[1] - 0.02) < 0.02
    assert abs(best.p_W[2] - 0.08) < 0.005
    assert best.n_W[2] > np.cos(np.radians(10))


def test_no_depth_gives_no_candidates():
    assert _candidates(np.zeros((H, W), np.float32)) == []
