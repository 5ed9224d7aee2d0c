"""How often the seal check passes a ball or a lying cylinder of each radius under depth noise.

    python -m perception.seal_scatter [--shape ball|cylinder] [--radii 22 23 ...] [--frames 60]
        [--distance 0.57] [--curvature-margin 1.1] [--lip-gap-margin 1.1]
        [--curvature-points 3000] [--bound-sigmas 2] [--seed 0]

Renders the ideal depth of one ball, or of one cylinder lying across the view, its
top ``--distance`` straight ahead of a 640x480 camera with a 45 degree vertical field
of view (the scenarios' camera), on a floor under it. Each frame adds the station
camera's Gaussian depth noise afresh (``--noise-stddev`` + ``--noise-quadratic`` z^2
per pixel, ``station.camera.DepthNoiseConfig``'s defaults) and runs the detector's
footprint check at the top as the detector does: the point at the 3x3 median depth,
the normal fitted over the cup's radius, the gripper's curvature limit times
``--curvature-margin`` and its rim gap over ``--lip-gap-margin``
(``station.sources.seal_check_of``), the fit's curvatures ``--bound-sigmas`` standard
errors tighter at the gripper's own limits.
Prints per radius whether the gripper's cup seals there (its rim test on the true
surface), the share of frames the check passes, the fitted curvature radius, and
the fit's scatter over the frames against the standard error it states. A
radius the cup cannot seal should pass in no frame: the detector sees every object
again in each frame, so a few percent is an attempt sooner or later.
"""

import argparse
import json
import sys

import numpy as np

from perception.encoding import window_median_depth
from perception.errors import UserError, cli_entry
from perception.postprocess import fit_normal
from perception.seal_check import (
    BOUND_SIGMAS,
    CUP_DIAMETER_M,
    CURVATURE_FACTOR,
    CURVATURE_MARGIN,
    CURVATURE_POINTS,
    LIP_GAP_MARGIN,
    LIP_SAMPLES,
    MAX_RIM_GAP_M,
    SealCheck,
    footprint_curvature_fit,
    footprint_seals,
    gripper_seal_check,
    lip_gap,
)

SHAPES = ("ball", "cylinder")
# The station camera's noise, station.camera.DepthNoiseConfig's (perception does not import
# station; tests/test_seal_scatter.py checks that they agree). The gripper's defaults are
# perception.seal_check's.
NOISE_STDDEV_M, NOISE_QUADRATIC = 0.0005, 0.002
WIDTH, HEIGHT, FOV_Y_DEG = 640, 480, 45.0
DEFAULT_RADII_MM = {"ball": (22.5, 23.0, 23.3, 23.6, 24.0, 24.5, 25.0, 25.5, 26.0, 27.0, 28.0),
                    "cylinder": (18.0, 19.0, 19.5, 20.0, 20.5, 21.0, 21.5, 22.0, 23.0, 24.0)}


def camera_matrix() -> np.ndarray:
    """K of the scenarios' camera: 640x480, 45 degrees vertical, square pixels."""
    focal = HEIGHT / 2 / np.tan(np.radians(FOV_Y_DEG) / 2)
    return np.array([[focal, 0.0, (WIDTH - 1) / 2], [0.0, focal, (HEIGHT - 1) / 2],
                     [0.0, 0.0, 1.0]])


def shape_depth(shape: str, radius_m: float, distance_m: float, K: np.ndarray) -> np.ndarray:
    """Ideal depth (m, HxW) of a ball, or a cylinder lying along the image's rows, whose
    top is ``distance_m`` straight ahead, on a floor plane under it."""
    u, v = np.meshgrid(np.arange(WIDTH), np.arange(HEIGHT))
    rays = np.stack([u, v, np.ones_like(u)], axis=-1).astype(float) @ np.linalg.inv(K).T
    centre = np.array([0.0, 0.0, distance_m + radius_m])
    # Intersect the ray t * r with the solid: |P(t r - c)|^2 = R^2, P dropping the axis.
    kept = rays if shape == "ball" else rays * [0.0, 1.0, 1.0]
    c = centre if shape == "ball" else centre * [0.0, 1.0, 1.0]
    a = np.sum(kept * kept, axis=-1)
    b = kept @ c
    disc = b * b - a * (c @ c - radius_m ** 2)
    t = np.where(disc > 0, (b - np.sqrt(np.maximum(disc, 0.0))) / a, np.inf)
    floor_z = distance_m + 2 * radius_m
    return np.minimum(t, floor_z)  # z of t * r, since the rays have unit z


def cup_seals(shape: str, radius_m: float, *, cup_radius_m: float, max_rim_gap_m: float,
              curvature_factor: float, lip_samples: int) -> bool:
    """Whether the gripper's own tests pass on the true surface: its curvature limit and
    its rim gap."""
    k_second = 1 / radius_m if shape == "ball" else 0.0
    return radius_m >= curvature_factor * cup_radius_m and lip_gap(
        1 / radius_m, k_second, radius_m=cup_radius_m, lip_samples=lip_samples) \
        <= max_rim_gap_m


def scatter(shape: str, radius_m: float, *, frames: int, distance_m: float, check: SealCheck,
            cup_radius_m: float, noise_stddev_m: float, noise_quadratic: float,
            rng: np.random.Generator) -> dict:
    """{"passed", "fitted_mm": (10%, 50%, 90%), "scatter", "stated_error"} over ``frames``
    noisy frames: the fitted radius's percentiles, the fitted curvature's standard
    deviation over the frames and the median standard error the fit states (both as a
    share of the true curvature)."""
    K = camera_matrix()
    ideal = shape_depth(shape, radius_m, distance_m, K)
    sigma = noise_stddev_m + noise_quadratic * ideal ** 2
    u, v = WIDTH // 2, HEIGHT // 2
    passed, fitted, curvatures, errors = 0, [], [], []
    for _ in range(frames):
        depth = (ideal + rng.standard_normal(ideal.shape) * sigma).astype(np.float32)
        p_C = np.linalg.solve(K, [u, v, 1.0]) * window_median_depth(
            depth, np.array([u]), np.array([v]), 1)[0]
        n_C = fit_normal(depth, u=u, v=v, p_C=p_C, K=K, radius_m=cup_radius_m)
        if n_C is None:
            n_C = -p_C / np.linalg.norm(p_C)
        passed += footprint_seals(depth, K=K, p_C=p_C, n_C=n_C, radius_m=cup_radius_m,
                                  check=check)
        k_first, _, error, _ = footprint_curvature_fit(
            depth, K=K, p_C=p_C, n_C=n_C, radius_m=check.curvature_patch * cup_radius_m,
            max_points=check.curvature_points)
        fitted.append(1000 / abs(k_first) if abs(k_first) > 0 else np.inf)
        curvatures.append(abs(k_first))
        errors.append(error)
    return {"passed": passed / frames,
            "fitted_mm": [round(float(np.nanpercentile(fitted, q)), 2) for q in (10, 50, 90)],
            "scatter": round(float(np.nanstd(curvatures) * radius_m), 4),
            "stated_error": round(float(np.nanmedian(errors) * radius_m), 4)}


@cli_entry
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m perception.seal_scatter",
                                     description=__doc__.split("\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--shape", choices=SHAPES, default="ball")
    parser.add_argument("--radii", type=float, nargs="+", default=None,
                        help="radii (mm); default: a band about the cup's limit")
    parser.add_argument("--frames", type=int, default=60, help="noisy frames per radius")
    parser.add_argument("--distance", type=float, default=0.57,
                        help="(m) camera to the shape's top (household: about 0.57)")
    parser.add_argument("--curvature-margin", type=float, default=CURVATURE_MARGIN,
                        help="the detector's seal_curvature_margin")
    parser.add_argument("--lip-gap-margin", type=float, default=LIP_GAP_MARGIN,
                        help="the detector's seal_lip_gap_margin")
    parser.add_argument("--curvature-points", type=int, default=CURVATURE_POINTS,
                        help="depth points the curvature is fitted to")
    parser.add_argument("--bound-sigmas", type=float, default=BOUND_SIGMAS,
                        help="the detector's seal_bound_sigmas (0: no bound tests)")
    parser.add_argument("--cup-diameter", type=float, default=CUP_DIAMETER_M, help="(m)")
    parser.add_argument("--max-rim-gap", type=float, default=MAX_RIM_GAP_M,
                        help="(m) the gripper's suction.max_rim_gap")
    parser.add_argument("--curvature-factor", type=float, default=CURVATURE_FACTOR,
                        help="the gripper's suction.min_radius_of_curvature_factor")
    parser.add_argument("--lip-samples", type=int, default=LIP_SAMPLES,
                        help="the gripper's suction.rim_samples")
    parser.add_argument("--noise-stddev", type=float, default=NOISE_STDDEV_M, help="(m)")
    parser.add_argument("--noise-quadratic", type=float, default=NOISE_QUADRATIC, help="(1/m)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    radii_mm = args.radii or DEFAULT_RADII_MM[args.shape]
    for key, value, valid, expected in (
            ("--frames", args.frames, args.frames >= 1, "at least 1 frame"),
            ("--radii", radii_mm, all(r > 0 for r in radii_mm), "radii > 0 (mm)"),
            ("--distance", args.distance, 0.2 <= args.distance <= 2.0, "0.2..2 (m)"),
            ("--curvature-margin", args.curvature_margin, args.curvature_margin >= 0,
             "a margin >= 0 (0: no curvature test)"),
            ("--lip-gap-margin", args.lip_gap_margin, args.lip_gap_margin >= 0,
             "a margin >= 0 (0: no lip-gap test)"),
            ("--bound-sigmas", args.bound_sigmas, args.bound_sigmas >= 0,
             "standard errors >= 0 (0: no bound tests)"),
            ("--cup-diameter", args.cup_diameter, 0 < args.cup_diameter <= 0.2,
             "a diameter in (0, 0.2] (m)"),
            ("--max-rim-gap", args.max_rim_gap, args.max_rim_gap > 0, "a gap > 0 (m)"),
            ("--curvature-factor", args.curvature_factor, args.curvature_factor >= 0,
             "a factor >= 0"),
            ("--lip-samples", args.lip_samples, args.lip_samples >= 3, "at least 3"),
            ("--noise-stddev", args.noise_stddev, args.noise_stddev >= 0, "noise >= 0 (m)"),
            ("--noise-quadratic", args.noise_quadratic, args.noise_quadratic >= 0,
             "noise >= 0 (1/m)")):
        if not valid:
            raise UserError(f"expected {expected}, got {value}", key=key)
    gripper = {"cup_radius_m": args.cup_diameter / 2, "max_rim_gap_m": args.max_rim_gap,
               "curvature_factor": args.curvature_factor, "lip_samples": args.lip_samples}
    try:  # Every other value is checked above: what is left is the points' floor.
        check = gripper_seal_check(args.curvature_margin, args.lip_gap_margin,
                                   curvature_points=args.curvature_points,
                                   bound_sigmas=args.bound_sigmas, **gripper)
    except ValueError as error:
        raise UserError(str(error), key="--curvature-points") from None
    rng = np.random.default_rng(args.seed)
    rows = []
    print(f"{args.shape}, top {args.distance} m away, {args.frames} frames per radius, "
          f"margins {args.curvature_margin} (curvature) and {args.lip_gap_margin} (lip gap), "
          f"bounds {args.bound_sigmas} standard errors, {args.curvature_points} curvature "
          f"points")
    for radius_mm in radii_mm:
        result = scatter(args.shape, radius_mm / 1000, frames=args.frames,
                         distance_m=args.distance, check=check,
                         cup_radius_m=gripper["cup_radius_m"],
                         noise_stddev_m=args.noise_stddev,
                         noise_quadratic=args.noise_quadratic, rng=rng)
        seals = cup_seals(args.shape, radius_mm / 1000, **gripper)
        low, mid, high = result["fitted_mm"]
        print(f"radius {radius_mm:5.1f} mm: cup seals {'yes' if seals else 'no '}; check "
              f"passes {result['passed']:.2f}; fitted {mid:.1f} mm ({low:.1f}-{high:.1f}); "
              f"curvature scatter {100 * result['scatter']:.1f}%, stated error "
              f"{100 * result['stated_error']:.1f}%", flush=True)
        rows.append({"radius_mm": radius_mm, "cup_seals": seals, **result})
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
