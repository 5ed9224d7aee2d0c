"""perception.background: what matches the empty container is never offered."""

import numpy as np
import pytest

from perception.background import EmptyCapture, fill_small_holes

K = np.array([[600.0, 0.0, 160.0], [0.0, 600.0, 120.0], [0.0, 0.0, 1.0]])


def _floor(noise_m: float = 0.0, seed: int = 0) -> np.ndarray:
    """A 320x240 depth image of a floor 0.7 m away, with Gaussian noise."""
    rng = np.random.default_rng(seed)
    return (0.7 + noise_m * rng.standard_normal((240, 320))).astype(np.float32)


def test_an_object_is_told_from_the_floor_under_sensor_noise():
    empty = _floor(0.003, seed=1)
    scene = _floor(0.003, seed=2)
    scene[100:160, 140:200] -= 0.03  # a box 3 cm tall, 60 px (7 cm) wide
    background = EmptyCapture(empty).compare(scene, K=K, cup_radius_m=0.01)
    assert background.matching_share > 0.93  # all but the box (5% of the image)
    assert background.matches[20:80, 20:80].mean() > 0.99  # the floor
    assert not background.matches[100:160, 140:200].any()  # the box
    assert background.offerable(np.array([170]), np.array([130]))[0]  # its middle
    assert not background.offerable(np.array([40]), np.array([40]))[0]  # the floor


def test_a_speck_or_an_edge_smaller_than_the_cup_is_not_offered():
    empty = _floor()
    scene = _floor()
    scene[50:53, 50:53] -= 0.05  # a 3x3 speck: far less than the cup's footprint
    scene[100:160, 140:200] -= 0.03
    background = EmptyCapture(empty).compare(scene, K=K, cup_radius_m=0.01)
    assert not background.matches[51, 51]  # it differs from the empty capture...
    assert not background.offerable(np.array([51]), np.array([51]))[0]  # ...but is no face
    # A corner of the box: a quarter of the footprint is box.
    assert not background.offerable(np.array([140]), np.array([100]))[0]


def test_holes_in_the_empty_capture_are_filled_when_small_and_unjudged_when_large():
    empty = _floor()
    empty[30:33, 30:33] = 0  # a small hole: filled from the floor around it
    empty[150:230, 10:90] = 0  # a large hole: nothing to compare with
    filled = fill_small_holes(empty)
    assert np.allclose(filled[30:33, 30:33], 0.7)
    assert np.all(filled[170:210, 30:70] == 0)
    background = EmptyCapture(empty).compare(_floor(), K=K, cup_radius_m=0.01)
    assert background.matches[31, 31]
    # The floor seen where the empty capture had no depth cannot be judged: it counts as
    # an object (the seal check and the network still decide).
    assert not background.matches[190, 50] and background.offerable(np.array([50]),
                                                                     np.array([190]))[0]


def test_a_camera_that_moved_matches_little():
    empty = _floor()
    for moved_m in (0.05, -0.05):  # the camera came 5 cm nearer, or went 5 cm back
        background = EmptyCapture(empty).compare(_floor() - moved_m, K=K, cup_radius_m=0.01)
        assert background.matching_share < 0.01


def test_bad_inputs_are_refused():
    with pytest.raises(ValueError, match="expected the empty capture"):
        EmptyCapture(_floor()[:100]).compare(_floor(), K=K, cup_radius_m=0.01)
    with pytest.raises(ValueError, match="tolerance"):
        EmptyCapture(_floor(), tolerance_m=0.0)
    with pytest.raises(ValueError, match="no valid pixel"):
        EmptyCapture(np.zeros((240, 320)))


def test_the_empty_capture_is_filled_once_and_points_map_to_its_pixels():
    empty = _floor()
    empty[30:33, 30:33] = 0
    capture = EmptyCapture(empty)
    assert np.all(capture.depth[30:33, 30:33] > 0)  # filled at construction
    scene = _floor()
    scene[100:160, 140:200] -= 0.03
    background = capture.compare(scene, K=K, cup_radius_m=0.01)
    # A camera-frame point on the box's middle and one on the floor, through K.
    on_box = 0.67 * np.linalg.solve(K, [170.0, 130.0, 1.0])
    on_floor = 0.7 * np.linalg.solve(K, [40.0, 40.0, 1.0])
    assert background.offerable_C(np.stack([on_box, on_floor])).tolist() == [True, False]
