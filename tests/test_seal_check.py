"""The cup-footprint seal check on synthetic depth images with known geometry."""

import numpy as np
import pytest

from perception.seal_check import (
    SealCheck,
    footprint_curvature_fit,
    footprint_curvature_radius,
    footprint_distances,
    footprint_seals,
    gripper_seal_check,
    lip_gap,
)

K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
W, H = 640, 480
RADIUS = 0.01  # a 20 mm cup
CHECK = SealCheck(tolerance_m=0.003, min_on_plane=0.9)


def _rays() -> np.ndarray:
    """Unit-z rays of every pixel, (H, W, 3)."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    uv1 = np.stack([u, v, np.ones_like(u)], axis=-1).astype(float)
    return uv1 @ np.linalg.inv(K).T


def _render(solid) -> np.ndarray:
    """Depth of the first solid point along each pixel ray near the image centre (rows
    140-339, columns 170-469; 0 elsewhere or where a ray meets nothing before 0.7 m):
    2 mm steps from 0.3 m, then bisection within the step."""
    rays = _rays()[140:340, 170:470]
    steps = np.arange(0.3, 0.7, 0.002)
    first = np.full(rays.shape[:2], len(steps))
    for i in range(len(steps) - 1, -1, -1):
        first[solid(rays * steps[i])] = i
    hit = first < len(steps)
    hi = steps[np.minimum(first, len(steps) - 1)]
    lo = hi - 0.002
    for _ in range(20):
        mid = (lo + hi) / 2
        inside = solid(rays * mid[..., None])
        hi, lo = np.where(inside, mid, hi), np.where(inside, lo, mid)
    depth = np.zeros((H, W), np.float32)
    depth[140:340, 170:470] = np.where(hit, (lo + hi) / 2, 0.0)
    return depth


def _check_at(depth, u, v, n_C=(0.0, 0.0, -1.0)) -> bool:
    p_C = np.linalg.solve(K, [u, v, 1.0]) * depth[v, u]
    return footprint_seals(depth, K=K, p_C=p_C, n_C=np.array(n_C), radius_m=RADIUS,
                           check=CHECK)


def test_a_flat_face_seals_and_its_edge_does_not():
    # A 6 cm box top 0.5 m away on a floor at 0.6 m.
    depth = _render(lambda p: np.where((np.abs(p[..., 0]) < 0.03) & (np.abs(p[..., 1]) < 0.03),
                                       p[..., 2] > 0.5, p[..., 2] > 0.6))
    assert _check_at(depth, 320, 240)
    edge_u = int(round(319.5 + 600 * 0.029 / 0.5))  # 1 mm inside the top's edge
    assert not _check_at(depth, edge_u, 240)


def test_a_thin_side_does_not_seal_but_a_wide_one_does():
    # Bars 8 mm and 40 mm wide, 5 cm above the floor.
    for half_width, seals in ((0.004, False), (0.02, True)):
        depth = _render(lambda p, hw=half_width: np.where(np.abs(p[..., 0]) < hw,
                                                          p[..., 2] > 0.5, p[..., 2] > 0.55))
        assert _check_at(depth, 320, 240) is seals


@pytest.mark.parametrize("radius, seals", [(0.012, False), (0.017, False), (0.019, False),
                                           (0.022, True), (0.03, True), (0.045, True)])
def test_a_lying_cylinder_seals_only_where_it_is_wide_enough(radius, seals):
    # Axis along camera y at depth 0.5 + radius; the crest faces the camera.
    axis_z = 0.5 + radius
    # Solid below the upper half of the cylinder (what the camera sees), so that each ray
    # crosses one surface.
    depth = _render(lambda p: (((np.abs(p[..., 0]) < radius) & (
        p[..., 2] > axis_z - np.sqrt(np.maximum(radius ** 2 - p[..., 0] ** 2, 0.0))))
        | (p[..., 2] > axis_z + radius)))
    assert _check_at(depth, 320, 240) is seals
    if abs(radius - 0.02) < 0.004:
        return  # Too near the gripper's 20 mm limit to tell apart under noise.
    # The same under 1.5 mm of depth noise, with p_C from a small window's median as the
    # detector takes it.
    noisy = depth + np.random.default_rng(0).normal(0, 0.0015, depth.shape).astype(np.float32)
    p_C = np.linalg.solve(K, [320, 240, 1.0]) * np.median(noisy[238:243, 318:323])
    assert footprint_seals(noisy, K=K, p_C=p_C, n_C=np.array([0.0, 0.0, -1.0]),
                           radius_m=RADIUS, check=CHECK) is seals
    radius_estimate = footprint_curvature_radius(noisy, K=K, p_C=p_C,
                                                 n_C=np.array([0.0, 0.0, -1.0]),
                                                 radius_m=RADIUS)
    assert radius_estimate == pytest.approx(radius, rel=0.25)


def test_an_obstruction_above_the_plane_fails():
    # A flat face at 0.5 m with a neighbour standing 1 cm proud of it under a third of
    # the lip.
    depth = _render(lambda p: np.where(p[..., 0] > 0.006, p[..., 2] > 0.49, p[..., 2] > 0.5))
    d = footprint_distances(depth, K=K, p_C=np.array([0.0, 0.0, 0.5]),
                            n_C=np.array([0.0, 0.0, -1.0]), radius_m=RADIUS)
    assert np.nanmax(d) == pytest.approx(0.01, abs=1e-3)
    assert not _check_at(depth, 320, 240)


def test_missing_depth_fails_only_when_most_of_the_footprint_is_unseen():
    depth = _render(lambda p: p[..., 2] > 0.5)
    holed = depth.copy()
    holed[:, 325:] = 0.0  # the right part of the footprint has no depth
    assert _check_at(holed, 320, 240)
    holed[:, :] = 0.0
    holed[240, 320] = 0.5
    assert not _check_at(holed, 320, 240)


def test_a_tilted_face_seals_with_its_own_normal():
    tilt = np.radians(30)
    n = np.array([np.sin(tilt), 0.0, -np.cos(tilt)])  # toward the camera
    depth = _render(lambda p: (p - np.array([0.0, 0.0, 0.5])) @ n < 0)
    assert _check_at(depth, 320, 240, n_C=n)
    assert not _check_at(depth, 320, 240)  # the wrong normal leaves the lip off it


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="tolerance_m"):
        SealCheck(tolerance_m=0.0)
    with pytest.raises(ValueError, match="min_on_plane"):
        SealCheck(min_on_plane=1.5)
    with pytest.raises(ValueError, match="min_radius_m"):
        SealCheck(min_radius_m=-0.01)
    with pytest.raises(ValueError, match="curvature_patch"):
        SealCheck(curvature_patch=0.9)
    with pytest.raises(ValueError, match="bound_sigmas"):
        SealCheck(bound_sigmas=-1.0)
    with pytest.raises(ValueError, match="bound_sigmas"):
        SealCheck(bound_min_radius_m=-0.02)


def test_a_detector_section_with_a_patch_under_the_lip_is_refused():
    from station.checks import ConfigProblem
    from station.sources import DetectorConfig, check_detector_config, seal_check_of
    from station.suction import SuctionConfig

    assert seal_check_of(DetectorConfig(seal_curvature_patch=2.0),
                         SuctionConfig()).curvature_patch == 2.0
    with pytest.raises(ConfigProblem, match="seal_curvature_patch"):
        check_detector_config(DetectorConfig(source="oracle", seal_curvature_patch=0.5))


def _lying_cylinder(radius: float, *, neighbour_above_m: float | None = None) -> np.ndarray:
    """Depth of a cylinder lying along camera y, its crest 0.5 m away, on a floor; with
    ``neighbour_above_m``, a block beside it (x > 12 mm) whose top stands that far proud
    of the crest."""
    axis_z = 0.5 + radius

    def solid(p):
        inside = ((np.abs(p[..., 0]) < radius) & (
            p[..., 2] > axis_z - np.sqrt(np.maximum(radius ** 2 - p[..., 0] ** 2, 0.0)))) \
            | (p[..., 2] > axis_z + radius)
        if neighbour_above_m is not None:
            inside |= (p[..., 0] > 0.012) & (p[..., 2] > 0.5 - neighbour_above_m)
        return inside

    return _render(solid)


def _fitted_radius(depth: np.ndarray, patch: float) -> float:
    p_C = np.linalg.solve(K, [320, 240, 1.0]) * np.median(depth[238:243, 318:323])
    return footprint_curvature_radius(depth, K=K, p_C=p_C, n_C=np.array([0.0, 0.0, -1.0]),
                                      radius_m=patch * RADIUS)


@pytest.mark.parametrize("patch", [1.0, 1.5, 2.0])
@pytest.mark.parametrize("radius", [0.015, 0.02, 0.03])
def test_the_fitted_radius_of_a_cylinder_or_a_sphere_has_no_parabola_bias(radius, patch):
    # A parabola fitted to a circle over 1.5 cup radii reads a 20 mm cylinder a tenth
    # narrow, a sphere more; the fit's circle correction takes that out on any disc.
    assert _fitted_radius(_lying_cylinder(radius), patch) == pytest.approx(radius, rel=0.02)
    sphere = _render(lambda p: (np.sum((p - [0.0, 0.0, 0.5 + radius]) ** 2, axis=-1)
                                < radius ** 2) | (p[..., 2] > 0.5 + radius))
    assert _fitted_radius(sphere, patch) == pytest.approx(radius, rel=0.03)


def test_a_wider_patch_scatters_less_under_depth_noise():
    clean = _lying_cylinder(0.02)
    rng = np.random.default_rng(3)
    fits = {1.0: [], 1.5: [], 2.0: []}
    for _ in range(24):
        noisy = clean + rng.normal(0, 0.001, clean.shape).astype(np.float32)
        for patch, found in fits.items():
            found.append(_fitted_radius(noisy, patch))
    spread = {patch: np.std(found) / 0.02 for patch, found in fits.items()}
    assert spread[1.5] < 0.6 * spread[1.0]
    assert spread[2.0] < 0.85 * spread[1.5]  # the station's default patch
    for patch in (1.5, 2.0):
        assert np.median(fits[patch]) == pytest.approx(0.02, rel=0.05)


def _fit_at_crest(depth: np.ndarray, patch: float = 2.0) -> tuple[float, float, float, float]:
    p_C = np.linalg.solve(K, [320, 240, 1.0]) * np.median(depth[238:243, 318:323])
    return footprint_curvature_fit(depth, K=K, p_C=p_C, n_C=np.array([0.0, 0.0, -1.0]),
                                   radius_m=patch * RADIUS)


def test_the_fit_states_a_standard_error_the_size_of_its_scatter():
    # Independent depth noise, as the fit's error assumes: over noisy frames the fitted
    # curvature scatters by about the standard error each frame states, and a clean
    # frame states almost none.
    clean = _lying_cylinder(0.02)
    rng = np.random.default_rng(5)
    curvatures, errors = [], []
    for _ in range(30):
        noisy = clean + rng.normal(0, 0.0015, clean.shape).astype(np.float32)
        k_first, _, error_first, error_second = _fit_at_crest(noisy)
        curvatures.append(abs(k_first))
        errors.append(error_first)
        assert error_first > 0 and error_second > 0
    assert np.std(curvatures) / np.median(errors) == pytest.approx(1.0, abs=0.35)
    k_first, _, error_first, _ = _fit_at_crest(clean)
    assert abs(k_first) == pytest.approx(50.0, rel=0.02)
    assert error_first < 0.2 * np.median(errors)


def _passes(depth: np.ndarray, check: SealCheck) -> bool:
    p_C = np.linalg.solve(K, [320, 240, 1.0]) * np.median(depth[238:243, 318:323])
    return footprint_seals(depth, K=K, p_C=p_C, n_C=np.array([0.0, 0.0, -1.0]),
                           radius_m=RADIUS, check=check)


def _passes_in_noise(clean: np.ndarray, checks: tuple[SealCheck, ...], *, sigma: float,
                     frames: int = 30, seed: int = 7) -> list[int]:
    """In how many of ``frames`` noisy copies of ``clean`` each check passes at the crest."""
    rng = np.random.default_rng(seed)
    passed = [0] * len(checks)
    for _ in range(frames):
        noisy = clean + rng.normal(0, sigma, clean.shape).astype(np.float32)
        for i, check in enumerate(checks):
            passed[i] += _passes(noisy, check)
    return passed


def test_the_bound_skips_an_unsure_fit_under_the_limit_and_keeps_a_sure_one():
    # A lying 19.8 mm cylinder, under the gripper's 20 mm limit, in 2 mm of depth noise
    # (the plane test loosened to leave the verdict to the curvature): the limit alone
    # passes it in some frames (a detector that tries many footprints offers one of
    # those); with the fit's curvature 2 standard errors tighter at the same limit, in
    # none, while 22 and 30 mm ones still pass in every frame.
    plain = SealCheck(min_radius_m=0.02, tolerance_m=0.006)
    bounded = SealCheck(min_radius_m=0.02, tolerance_m=0.006, bound_sigmas=2.0,
                        bound_min_radius_m=0.02)
    thin_plain, thin_bounded = _passes_in_noise(_lying_cylinder(0.0198), (plain, bounded),
                                                sigma=0.002)
    assert thin_plain >= 3
    assert thin_bounded == 0
    for radius in (0.022, 0.03):
        assert _passes_in_noise(_lying_cylinder(radius), (bounded,), sigma=0.002)[0] >= 28
    # Without noise the fit is sure: the bound changes no verdict.
    for radius, seals in ((0.019, False), (0.022, True)):
        clean = _lying_cylinder(radius)
        assert _passes(clean, bounded) is seals
        assert _passes(clean, plain) is seals


def test_the_bound_on_the_lip_gap_skips_an_unsure_ball():
    # A 23.2 mm ball leaves the gripper's lip a gap just over 2 mm; in 2 mm of noise the
    # gap predicted from the fit alone is under it in some frames, the bound's in none,
    # and a 30 mm ball passes both.
    plain = SealCheck(min_radius_m=0.0, max_lip_gap_m=0.002, tolerance_m=0.006)
    bounded = SealCheck(min_radius_m=0.0, max_lip_gap_m=0.002, tolerance_m=0.006,
                        bound_sigmas=2.0, bound_max_lip_gap_m=0.002)
    tight_plain, tight_bounded = _passes_in_noise(_ball(0.0232), (plain, bounded),
                                                  sigma=0.002, seed=11)
    assert tight_plain >= 3
    assert tight_bounded == 0
    assert _passes_in_noise(_ball(0.03), (bounded,), sigma=0.002, seed=11)[0] >= 28


@pytest.mark.parametrize(("curvature", "lip_gap"),
                         [(1.1, 1.1), (1.05, 1.1), (1.0, 1.05), (0.0, 1.1), (1.1, 0.0)])
def test_the_default_gripper_check_is_the_stations(curvature, lip_gap):
    # Tools that run without the station (perception.evaluate, perception.seal_scatter)
    # build the station's check from perception's copy of the gripper's defaults; each
    # test has its own margin, 0 turning it off.
    from station.sources import DetectorConfig, seal_check_of
    from station.suction import SuctionConfig

    station = seal_check_of(DetectorConfig(seal_curvature_margin=curvature,
                                           seal_lip_gap_margin=lip_gap), SuctionConfig())
    assert gripper_seal_check(curvature, lip_gap) == station
    assert gripper_seal_check() == seal_check_of(DetectorConfig(), SuctionConfig())
    assert station.min_radius_m == pytest.approx(0.02 * curvature)
    assert station.max_lip_gap_m == (pytest.approx(0.002 / lip_gap) if lip_gap else 0.0)
    # The bounds sit at the gripper's own limits, without the margins, and go with them.
    assert station.bound_sigmas == 2.0
    assert station.bound_min_radius_m == (pytest.approx(0.02) if curvature else 0.0)
    assert station.bound_max_lip_gap_m == (pytest.approx(0.002) if lip_gap else 0.0)
    unbounded = seal_check_of(DetectorConfig(seal_curvature_margin=curvature,
                                             seal_lip_gap_margin=lip_gap,
                                             seal_bound_sigmas=0.0), SuctionConfig())
    assert unbounded == gripper_seal_check(curvature, lip_gap, bound_sigmas=0.0)
    assert unbounded.bound_sigmas == 0.0


def test_a_negative_lip_gap_margin_is_refused():
    from station.checks import ConfigProblem
    from station.sources import DetectorConfig, check_detector_config

    with pytest.raises(ConfigProblem, match="seal_lip_gap_margin"):
        check_detector_config(DetectorConfig(source="oracle", seal_lip_gap_margin=-0.1))
    with pytest.raises(ConfigProblem, match="seal_bound_sigmas"):
        check_detector_config(DetectorConfig(source="oracle", seal_bound_sigmas=-1.0))


def test_the_station_check_holds_the_gripper_curvature_limit_itself():
    # The fit over 2 cup radii is sharp enough that the station checks at the gripper's
    # own 20 mm (its bound guards the fit's scatter): a lying 19.8 mm cylinder is skipped,
    # a 20.5 mm one the cup seals is kept. A margin of 1.05 (the default before) skips
    # both; a margin of 0 (and no bound) has no curvature test.
    from station.sources import DetectorConfig, seal_check_of
    from station.suction import SuctionConfig

    def seals(radius: float, config: DetectorConfig) -> bool:
        depth = _lying_cylinder(radius)
        p_C = np.linalg.solve(K, [320, 240, 1.0]) * depth[240, 320]
        return footprint_seals(depth, K=K, p_C=p_C, n_C=np.array([0.0, 0.0, -1.0]),
                               radius_m=RADIUS, check=seal_check_of(config, SuctionConfig()))

    assert seal_check_of(DetectorConfig(), SuctionConfig()).min_radius_m == pytest.approx(0.02)
    assert not seals(0.0198, DetectorConfig())
    assert seals(0.0205, DetectorConfig())
    assert not seals(0.0205, DetectorConfig(seal_curvature_margin=1.05))
    assert seals(0.0198, DetectorConfig(seal_curvature_margin=0.0))


@pytest.mark.parametrize("radius", [0.015, 0.03])
def test_lying_cylinder_radii_are_fitted_from_a_scene_file(tmp_path, radius, capsys):
    # A cylinder lying along camera y under a camera looking straight down (world z up).
    import json

    from perception.seal_agreement import lying_cylinder_radii, main
    axis_z = 0.5 + radius
    depth = _render(lambda p: (((np.abs(p[..., 0]) < radius) & (
        p[..., 2] > axis_z - np.sqrt(np.maximum(radius ** 2 - p[..., 0] ** 2, 0.0))))
        | (p[..., 2] > axis_z + radius)))
    label = np.where((depth > 0) & (depth < axis_z), 3, -1).astype(np.int32)
    X_WC = np.diag([1.0, -1.0, -1.0, 1.0])
    X_WC[2, 3] = 1.0  # camera 1 m up, so the crest is at world z = 0.5 - radius
    X_WO = np.eye(4)  # object frame: axis (z) along world y, centre under the camera
    X_WO[:3, :3] = [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]
    X_WO[2, 3] = 1.0 - axis_z
    records = [{"class": "CylinderSpec", "radius": radius, "length": 0.1}]
    np.savez(tmp_path / "scene_00000.npz", depth=depth, label=label, K=K, X_WC=X_WC,
             object_poses=X_WO[None], object_specs=np.array([[radius, 0.1, 0.1, 3]]),
             objects_json=np.array(json.dumps(records)),
             rgb=np.zeros((*depth.shape, 3), np.uint8),
             workspace_min_W=np.array([-0.12, -0.12, 0.0]),
             workspace_max_W=np.array([0.12, 0.12, 0.6]))
    (tmp_path / "index.json").write_text(json.dumps(
        {"version": 1, "scenario": "x", "seed": 0,
         "scenes": [{"id": "scene_00000", "file": "scene_00000.npz", "split": "test"}]}))
    (row,) = lying_cylinder_radii([tmp_path / "scene_00000.npz"], cup_radius_m=RADIUS)
    assert row[0] == radius and row[1] == pytest.approx(radius, rel=0.15)
    assert main(["--data", str(tmp_path), "--cylinder-radii"]) == 0
    out = capsys.readouterr().out
    assert "(1 cylinders)" in out and ("1.00 pass 20 mm" in out) is (radius > 0.02)
    # The curvature input channel reads the same crest more coarsely: its smoothing takes
    # in the drop at a thin cylinder's sides, which reads it thinner still (15 mm as
    # about 11), but on the right side of the cup's 20 mm limit.
    (row,) = lying_cylinder_radii([tmp_path / "scene_00000.npz"], cup_radius_m=RADIUS,
                                  channel=True)
    assert row[0] == radius and bool(row[1] > 0.02) is (radius > 0.02)
    assert row[1] == pytest.approx(radius, rel=0.1 if radius > 0.02 else 0.3)


def _ball(radius: float) -> np.ndarray:
    """Depth of a ball whose top is 0.5 m straight ahead, on a floor behind it."""
    return _render(lambda p: (np.sum((p - [0.0, 0.0, 0.5 + radius]) ** 2, axis=-1)
                              < radius ** 2) | (p[..., 2] > 0.5 + radius))


@pytest.mark.parametrize(("radius", "seals"), [(0.022, False), (0.024, False), (0.03, True)])
def test_a_ball_the_lip_gap_rejects_passes_the_curvature_limit(radius, seals):
    # The station's check for a 20 mm cup: curvature radius at least 22 mm, the predicted
    # gap at most 2 mm / 1.1. A ball sags under the lip in every direction, so the gripper
    # leaks on a ball under about 23.4 mm that the curvature limit alone lets through.
    curvature_only = SealCheck(min_radius_m=0.022)
    with_gap = SealCheck(min_radius_m=0.022, max_lip_gap_m=0.002 / 1.1)
    p_C = np.array([0.0, 0.0, 0.5])
    n_C = np.array([0.0, 0.0, -1.0])
    depth = _ball(radius)
    assert footprint_seals(depth, K=K, p_C=p_C, n_C=n_C, radius_m=RADIUS,
                           check=curvature_only)
    assert footprint_seals(depth, K=K, p_C=p_C, n_C=n_C, radius_m=RADIUS,
                           check=with_gap) is seals
    # A lying cylinder of the ball's radius gaps less: the gap test leaves it to the
    # curvature limit.
    cylinder = _lying_cylinder(radius)
    assert footprint_seals(cylinder, K=K, p_C=p_C, n_C=n_C, radius_m=RADIUS,
                           check=with_gap)


def test_the_lip_gap_of_a_plane_is_zero_and_of_a_tight_curve_infinite():
    assert lip_gap(0.0, 0.0, radius_m=RADIUS, lip_samples=8) == pytest.approx(0.0, abs=1e-12)
    assert lip_gap(-1 / 0.009, 0.0, radius_m=RADIUS, lip_samples=8) == float("inf")
    # Saddle and dome of equal curvature magnitudes: the dome's centre sits off the lip's
    # plane, the saddle's lip points alternate about it.
    dome = lip_gap(-40.0, -40.0, radius_m=RADIUS, lip_samples=8)
    saddle = lip_gap(-40.0, 40.0, radius_m=RADIUS, lip_samples=8)
    sag = 0.025 - np.sqrt(0.025 ** 2 - RADIUS ** 2)  # of a 25 mm circle under the lip
    assert dome == pytest.approx(sag * 8 / 9, rel=1e-6)  # 8 lip points at sag, 1 at 0
    assert saddle == pytest.approx(sag, rel=1e-6)
    with pytest.raises(ValueError, match="max_lip_gap_m"):
        SealCheck(max_lip_gap_m=-0.001)
