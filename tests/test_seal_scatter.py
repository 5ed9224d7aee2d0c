"""The seal check under the station camera's depth noise (perception.seal_scatter)."""

import numpy as np
import pytest

from perception import seal_scatter
from perception.seal_check import (
    CURVATURE_MARGIN,
    LIP_GAP_MARGIN,
    SealCheck,
    gripper_seal_check,
)
from perception.seal_scatter import (
    camera_matrix,
    cup_seals,
    main,
    scatter,
    shape_depth,
)

GRIPPER = {"cup_radius_m": seal_scatter.CUP_DIAMETER_M / 2,
           "max_rim_gap_m": seal_scatter.MAX_RIM_GAP_M,
           "curvature_factor": seal_scatter.CURVATURE_FACTOR,
           "lip_samples": seal_scatter.LIP_SAMPLES}


STATION_MARGINS = (CURVATURE_MARGIN, LIP_GAP_MARGIN)


def _passes(radius_m: float, *, shape: str = "ball",
            curvature_points: int = seal_scatter.CURVATURE_POINTS,
            frames: int = 60, margins: tuple[float, float] = STATION_MARGINS) -> float:
    return scatter(shape, radius_m, frames=frames, distance_m=0.57,
                   check=gripper_seal_check(*margins, curvature_points=curvature_points,
                                            **GRIPPER),
                   cup_radius_m=GRIPPER["cup_radius_m"],
                   noise_stddev_m=seal_scatter.NOISE_STDDEV_M,
                   noise_quadratic=seal_scatter.NOISE_QUADRATIC,
                   rng=np.random.default_rng(0))["passed"]


def test_the_tool_uses_the_station_cameras_noise():
    from station.camera import DepthNoiseConfig
    noise = DepthNoiseConfig()
    assert (noise.stddev_m, noise.stddev_quadratic) \
        == (seal_scatter.NOISE_STDDEV_M, seal_scatter.NOISE_QUADRATIC)


def test_the_ideal_shapes_top_is_at_the_distance_and_the_cup_seals_balls_from_23_4_mm():
    K = camera_matrix()
    for shape in ("ball", "cylinder"):
        depth = shape_depth(shape, 0.025, 0.57, K)
        assert depth[240, 320] == pytest.approx(0.57, abs=2e-4)
        assert depth.max() == pytest.approx(0.57 + 0.05)
    assert not cup_seals("ball", 0.0233, **GRIPPER)
    assert cup_seals("ball", 0.0236, **GRIPPER)
    assert not cup_seals("cylinder", 0.0195, **GRIPPER)
    assert cup_seals("cylinder", 0.0205, **GRIPPER)


def test_balls_the_cup_cannot_seal_are_almost_never_offered_under_noise():
    # The detector sees each ball afresh in every frame, so a few percent of frames is an
    # attempt sooner or later. Fitted to every second row and column (900 points), the
    # curvature scattered enough that these passed in 3 of these 180 frames (none now).
    passed = sum(_passes(r) for r in (0.0225, 0.0230, 0.0233)) * 60
    assert passed <= 1


def test_the_curvature_margin_keeps_lying_cylinders_the_cup_seals_and_skips_thinner_ones():
    # At the station's 1.05 lying cylinders under the gripper's 20 mm almost never pass
    # under the camera's noise (19.5 mm in 1% of frames, 19.8 mm in 2%); at 1.1 (the
    # margin before) most of the 20.5-21.5 mm ones that the cup seals were skipped, which
    # cost the cylinders scenario 3 points of clearance.
    assert sum(_passes(r, shape="cylinder") for r in (0.018, 0.019, 0.0195)) * 60 <= 1
    kept = sum(_passes(r, shape="cylinder") for r in (0.0205, 0.021, 0.0215))
    kept_at_1_1 = sum(_passes(r, shape="cylinder", margins=(1.1, 1.1))
                      for r in (0.0205, 0.021, 0.0215))
    assert kept >= kept_at_1_1 + 0.5, (kept, kept_at_1_1)


def test_sealable_balls_and_cylinders_well_past_the_limit_are_kept():
    assert _passes(0.028) >= 0.9
    assert _passes(0.024, shape="cylinder") >= 0.9


def test_a_curvature_fit_needs_a_dozen_points():
    with pytest.raises(ValueError, match="curvature_points"):
        SealCheck(curvature_points=5)


def test_the_cli_prints_each_radius_and_rejects_bad_values(capsys):
    assert main(["--radii", "23", "28", "--frames", "3"]) == 0
    out = capsys.readouterr().out
    assert "radius  23.0 mm: cup seals no" in out and "radius  28.0 mm: cup seals yes" in out
    assert main(["--frames", "0"]) == 2
    assert "--frames" in capsys.readouterr().err
    for key, bad in (("--curvature-points", "3"), ("--lip-samples", "2"),
                     ("--cup-diameter", "0"), ("--max-rim-gap", "-0.001"),
                     ("--noise-quadratic", "-1"), ("--distance", "5"),
                     ("--curvature-margin", "-0.1"), ("--lip-gap-margin", "-1")):
        assert main([key, bad]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error:") and key in err and len(err.splitlines()) == 1
