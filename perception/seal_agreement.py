"""How the seal check agrees with a dataset's physics labels.

    python -m perception.seal_agreement --data data/mixed [--scenes 30] [--samples 40] [--seed 0]
        [--seal-tolerance 0.003] [--min-on-plane 0.9]
    python -m perception.seal_agreement --data data/mixed --cylinder-radii [--scenes 80]
        [--curvature-channel]

On the last ``--scenes`` scenes of each dataset, samples ``--samples`` object
pixels labelled graspable and as many labelled not, and runs the footprint
check (:mod:`perception.seal_check`) at each, with the normal fitted as the
detector fits it. Prints, for the sensor's (degraded) depth and the clean
depth, the share of graspable pixels it keeps and of the others it keeps.
``--cylinder-radii`` measures instead how the curvature radius fitted to the depth
scatters about the true radius of lying cylinders, the reason for the station's
curvature margin (``perception.seal_check.CURVATURE_MARGIN``); with
``--curvature-channel``, the radius the ``rgbpoints_curvature`` input channel reads
there instead (:mod:`perception.curvature`, on the network's 128x128 grid).
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from perception.encoding import (
    CURVATURE_SCALE_M,
    INPUT_SIZE,
    Crop,
    encode,
    read_index,
    window_median_depth,
)
from perception.errors import UserError, cli_entry
from perception.postprocess import fit_normal
from perception.scene_files import read_scene
from perception.seal_check import (
    CURVATURE_MARGIN,
    SealCheck,
    footprint_curvature_radius,
    footprint_seals,
)


def agreement(scene_files: list[Path], *, check: SealCheck, cup_radius_m: float,
              samples: int, seed: int, depth_key: str) -> dict:
    """{"kept_graspable", "kept_other", "pixels"} over the scenes' object pixels."""
    rng = np.random.default_rng(seed)
    kept = {1: [], 0: []}
    for path in scene_files:
        with np.load(path) as scene:
            depth, label, mask, K = (scene[depth_key], scene["label"], scene["mask"],
                                     scene["K"])
        for graspable in (1, 0):
            vs, us = np.nonzero((label >= 0) & (mask == graspable) & (depth > 0))
            for i in rng.choice(len(vs), min(samples, len(vs)), replace=False):
                u, v = int(us[i]), int(vs[i])
                p_C = np.linalg.solve(K, [u, v, 1.0]) * depth[v, u]
                n_C = fit_normal(depth, u=u, v=v, p_C=p_C, K=K, radius_m=cup_radius_m)
                if n_C is None:
                    n_C = -p_C / np.linalg.norm(p_C)
                kept[graspable].append(footprint_seals(depth, K=K, p_C=p_C, n_C=n_C,
                                                       radius_m=cup_radius_m, check=check))
    return {"kept_graspable": float(np.mean(kept[1])) if kept[1] else None,
            "kept_other": float(np.mean(kept[0])) if kept[0] else None,
            "pixels": [len(kept[1]), len(kept[0])]}


RADIUS_BANDS_M = ((0.012, 0.016), (0.016, 0.02), (0.02, 0.024), (0.024, 0.03), (0.03, 0.045))


LYING_CLASSES = ("CylinderSpec", "CapsuleSpec")  # a capsule's middle is a cylinder too


def curvature_input(scene: dict, depth: np.ndarray) -> tuple[np.ndarray, Crop]:
    """The scene's ``rgbpoints_curvature`` network input and its crop."""
    return encode(scene["rgb"], depth, mode="rgbpoints_curvature", K=scene["K"],
                  X_WC=scene["X_WC"], workspace_min_W=scene["workspace_min_W"],
                  workspace_max_W=scene["workspace_max_W"])


def channel_radius(x: np.ndarray, crop: Crop, u: int, v: int) -> float:
    """The radius (m) the curvature channel of input ``x`` reads at image pixel (u, v):
    1/k of the grid cell there (inf where it reads flat or concave, NaN where it has no
    point)."""
    row, col = crop.image_to_grid(u, v, size=INPUT_SIZE)
    r, c = (int(np.clip(np.rint(float(a)), 0, INPUT_SIZE - 1)) for a in (row, col))
    value = float(x[6, r, c])
    if value == 0.0:
        return float("nan")
    k = (value - 0.5) / CURVATURE_SCALE_M
    return 1.0 / k if k > 0 else float("inf")


def lying_cylinder_radii(scene_files: list[Path], *, cup_radius_m: float,
                         depth_key: str = "depth", curvature_patch: float = 1.0,
                         channel: bool = False) -> np.ndarray:
    """(N, 2): each lying cylinder's (or capsule's) true radius and the curvature radius
    fitted to the depth at the visible top of its middle (axis within about 12 degrees of
    level, that pixel showing it) over a disc of ``curvature_patch`` cup radii, from the
    scenes' saved specs and poses. ``channel``: the radius the curvature input channel
    reads there instead (:func:`channel_radius`)."""
    rows = []
    for path in scene_files:
        scene = read_scene(path)
        if "objects_json" not in scene:  # the first generator's scenes: no specs to read
            continue
        depth = scene[depth_key].astype(np.float64)
        label, K, X_WC = scene["label"], scene["K"], scene["X_WC"]
        records = json.loads(str(scene["objects_json"]))
        poses, bodies = scene["object_poses"], scene["object_specs"][:, 3].astype(int)
        depth[~(depth > 0)] = np.nan
        X_CW = np.linalg.inv(X_WC)
        encoded = None  # the curvature input, made at the scene's first cylinder
        for record, X_WO, body in zip(records, poses, bodies, strict=True):
            axis_W = X_WO[:3, 2]
            if record.get("class") not in LYING_CLASSES or abs(axis_W[2]) > 0.2:
                continue
            up_W = np.array([0.0, 0.0, 1.0]) - axis_W * axis_W[2]
            p_W = X_WO[:3, 3] + record["radius"] * up_W / np.linalg.norm(up_W)
            uvw = K @ (X_CW[:3, :3] @ p_W + X_CW[:3, 3])
            u, v = int(round(uvw[0] / uvw[2])), int(round(uvw[1] / uvw[2]))
            if not (0 <= u < depth.shape[1] and 0 <= v < depth.shape[0]) \
                    or label[v, u] != body:
                continue
            z = window_median_depth(depth, np.array([u]), np.array([v]), 1)[0]
            if not np.isfinite(z):
                continue
            if channel:
                encoded = encoded or curvature_input(scene, np.nan_to_num(depth))
                rows.append((record["radius"], channel_radius(*encoded, u, v)))
                continue
            p_C = np.linalg.solve(K, [u, v, 1.0]) * z
            n_C = fit_normal(depth, u=u, v=v, p_C=p_C, K=K, radius_m=cup_radius_m)
            if n_C is not None:
                rows.append((record["radius"], footprint_curvature_radius(
                    depth, K=K, p_C=p_C, n_C=n_C, radius_m=curvature_patch * cup_radius_m)))
    return np.array(rows, dtype=float).reshape(-1, 2)


def radius_report(rows: np.ndarray, limits_m: tuple[float, ...]) -> list[str]:
    """Per band of true radius: the median fitted radius and the share passing each limit."""
    lines = []
    for lo, hi in RADIUS_BANDS_M:
        fitted = rows[(rows[:, 0] >= lo) & (rows[:, 0] < hi), 1]
        if not len(fitted):
            continue
        passes = ", ".join(f"{np.mean(fitted >= limit):.2f} pass {1000 * limit:.0f} mm"
                           for limit in limits_m)
        lines.append(f"radius {1000 * lo:.0f}-{1000 * hi:.0f} mm ({len(fitted)} cylinders): "
                     f"read median {1000 * np.nanmedian(fitted):.1f} mm; {passes}")
    return lines


@cli_entry
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m perception.seal_agreement",
                                     description=__doc__.split("\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--data", nargs="+", required=True, help="dataset directories")
    parser.add_argument("--scenes", type=int, default=30, help="last scenes of each dataset")
    parser.add_argument("--samples", type=int, default=40,
                        help="pixels of each kind per scene")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cup-diameter", type=float, default=0.02, help="(m)")
    parser.add_argument("--min-curvature-radius", type=float, default=0.02,
                        help="(m): the gripper's limit, 2 cup radii in the scenarios")
    parser.add_argument("--seal-tolerance", type=float, default=SealCheck.tolerance_m,
                        help="(m): the footprint's largest distance from the plane")
    parser.add_argument("--min-on-plane", type=float, default=SealCheck.min_on_plane,
                        help="share of footprint samples that must lie within the tolerance")
    parser.add_argument("--curvature-patch", type=float, default=SealCheck.curvature_patch,
                        help="radius of the disc the curvature is fitted over, in cup radii")
    parser.add_argument("--cylinder-radii", action="store_true",
                        help="instead: the fitted curvature radius of lying cylinders "
                             "against their true radius, and the share passing the limit "
                             "with and without the station's margin")
    parser.add_argument("--curvature-channel", action="store_true",
                        help="with --cylinder-radii: the radius the rgbpoints_curvature "
                             "input channel reads instead of the seal check's fit")
    args = parser.parse_args(argv)
    if not args.seal_tolerance > 0:
        raise UserError(f"expected a positive tolerance (m), got {args.seal_tolerance}",
                        key="--seal-tolerance")
    if not 0 < args.min_on_plane <= 1:
        raise UserError(f"expected a share in (0, 1], got {args.min_on_plane}",
                        key="--min-on-plane")
    if args.scenes < 1 or args.samples < 1:
        raise UserError("expected --scenes and --samples >= 1", key="--scenes")
    if not args.cup_diameter > 0:
        raise UserError(f"expected a positive diameter (m), got {args.cup_diameter}",
                        key="--cup-diameter")
    if not args.min_curvature_radius >= 0:
        raise UserError(f"expected a radius >= 0 (m), got {args.min_curvature_radius}",
                        key="--min-curvature-radius")
    if not args.curvature_patch >= 1:
        raise UserError(f"expected at least 1 cup radius, got {args.curvature_patch}",
                        key="--curvature-patch")
    check = SealCheck(tolerance_m=args.seal_tolerance, min_on_plane=args.min_on_plane,
                      min_radius_m=args.min_curvature_radius,
                      curvature_patch=args.curvature_patch)
    if args.cylinder_radii:
        files = [Path(d) / e["file"] for d in args.data for e in read_index(d)[-args.scenes:]]
        rows = lying_cylinder_radii(files, cup_radius_m=args.cup_diameter / 2,
                                    curvature_patch=args.curvature_patch,
                                    channel=args.curvature_channel)
        limit = args.min_curvature_radius
        lines = radius_report(rows, (limit, CURVATURE_MARGIN * limit))
        print("\n".join(lines) if lines else "no lying cylinder is seen in these scenes "
              "(or they record no object specs)")
        return 0
    report = {}
    for data in args.data:
        files = [Path(data) / entry["file"] for entry in read_index(data)][-args.scenes:]
        for depth_key in ("depth", "depth_ground_truth"):
            result = agreement(files, check=check, cup_radius_m=args.cup_diameter / 2,
                               samples=args.samples, seed=args.seed, depth_key=depth_key)
            report[f"{data} {depth_key}"] = result
            print(f"{data} ({depth_key}): keeps {result['kept_graspable']:.3f} of graspable "
                  f"and {result['kept_other']:.3f} of other object pixels "
                  f"({result['pixels'][0]} and {result['pixels'][1]})")
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
