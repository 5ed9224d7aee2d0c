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
            frames: int = 60, margins: tuple[float, float] = STATION_MARGINS,
            bound_sigmas: float = seal_scatter.BOUND_SIGMAS, distance_m: float = 0.57) -> float:
    return scatter(shape, radius_m, frames=frames, distance_m=distance_m,
                   check=gripper_seal_check(*margins, curvature_points=curvature_points,
                                            bound_sigmas=bound_sigmas, **GRIPPER),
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


def test_the_check_keeps_lying_cylinders_the_cup_seals_and_skips_thinner_ones():
    # Under the camera's noise at 0.57 m the fit over 2 cup radii scatters by well under
    # 1%: at the gripper's own 20 mm, with the bound, no lying cylinder under it passes
    # and most of the 20.5-21.5 mm ones the cup seals do. The margin of 1.05 of the
    # looser fit before skips almost all of those.
    assert sum(_passes(r, shape="cylinder") for r in (0.0190, 0.0195, 0.0198)) == 0
    kept = [_passes(r, shape="cylinder") for r in (0.0205, 0.021, 0.0215)]
    assert min(kept) >= 0.8, kept
    kept_at_1_05 = sum(_passes(r, shape="cylinder", margins=(1.05, LIP_GAP_MARGIN))
                       for r in (0.0205, 0.021, 0.0215))
    assert sum(kept) >= kept_at_1_05 + 0.5, (kept, kept_at_1_05)


def test_the_bound_skips_thin_cylinders_in_a_far_view():
    # At 0.85 m the fit scatters about three times as much: the gripper's limit alone
    # lets lying cylinders just under it through in some frames, the bound in none.
    thin = (0.0195, 0.0198)
    alone = sum(_passes(r, shape="cylinder", bound_sigmas=0.0, distance_m=0.85) for r in thin)
    bounded = sum(_passes(r, shape="cylinder", distance_m=0.85) for r in thin)
    assert alone * 60 >= 3
    assert bounded == 0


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
    assert "curvature scatter" in out and "stated error" in out
    assert main(["--frames", "0"]) == 2
    assert "--frames" in capsys.readouterr().err
    for key, bad in (("--curvature-points", "3"), ("--lip-samples", "2"),
                     ("--cup-diameter", "0"), ("--max-rim-gap", "-0.001"),
                     ("--noise-quadratic", "-1"), ("--distance", "5"),
                     ("--curvature-margin", "-0.1"), ("--lip-gap-margin", "-1"),
                     ("--bound-sigmas", "-1")):
        assert main([key, bad]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error:") and key in err and len(err.splitlines()) == 1
