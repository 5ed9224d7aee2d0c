"""Tiles a large workspace so the network sees it at the scale it was trained at.

The network's input is the workspace box's image crop resampled to 128x128, so
one input pixel spans more of the scene the larger the box: a table seen whole,
or a tote twice the training tote's size, shows every object at half the size
the network learned. The shipped model's training scenes span 3.4-4.6 mm per
input pixel (5th-95th percentile of :func:`input_scale_mm` over two of its sets'
543 scenes), and its
first candidate lands on a graspable pixel less often the coarser the crop: on
the one-family capsule set, 0.88 of the time with the data's own box, 0.66 with
a box twice as wide (0.76 tiled; ``python -m perception.tiling --data DIR
--weights FILE`` measures it).

:func:`plan_tiles` splits the box's x-y extent into overlapping tiles (the full
height each), as few as keep every tile's scale at most ``max_mm_per_pixel``.
Each tile is encoded and scored on its own; candidates from all tiles are merged
by score with 3-D non-maximum suppression (:func:`merge_candidates`). Tiles
overlap by ``overlap_m``, so an object up to that size lies wholly in one tile.
A box already at the training scale is one tile: nothing changes.
"""

import argparse
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from perception.candidates import SuctionCandidate, sort_candidates
from perception.encoding import (
    INPUT_SIZE,
    Crop,
    PerceptionError,
    compute_crop,
    encode,
    load_scene,
    points_encoding,
    split_entries,
    valid_depth,
)
from perception.errors import cli_entry
from perception.inference import prepare_for_inference
from perception.postprocess import select_candidates
from perception.unet import load_weights

# A little over the shipped model's training data, 95% of whose scenes are at most 4.6 mm
# per input pixel (the 5th percentile 3.4 mm, over v5_round and dr_household: python -m
# perception.tiling --data DIR ... prints them), so that the station's own totes (3.9 mm,
# the larger dense tote's 4.75) stay one crop.
MAX_MM_PER_PIXEL = 5.0
TILE_OVERLAP_M = 0.10  # the largest household object lies whole in some tile
MAX_TILES_PER_AXIS = 6


@dataclass(frozen=True)
class Tile:
    """One part of the workspace: its box (min, max) in the workspace's frame and crop."""

    box: tuple[np.ndarray, np.ndarray]
    crop: Crop


def input_scale_mm(crop: Crop, *, depth: np.ndarray, K: np.ndarray,
                   size: int = INPUT_SIZE) -> float:
    """Millimetres of the scene one input pixel spans (the coarser of its two axes), at the
    median depth the crop sees (inf when it sees none)."""
    region = crop.cut(np.asarray(depth, dtype=np.float32))
    seen = valid_depth(region)
    if not seen.any():
        return float("inf")
    z = float(np.median(region[seen]))
    K = np.asarray(K, dtype=float)
    return 1000.0 * z * max(crop.width / size / K[0, 0], crop.height / size / K[1, 1])


def _split(box: tuple[np.ndarray, np.ndarray], nx: int, ny: int,
           overlap_m: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """nx x ny boxes covering ``box``'s x-y extent, neighbours overlapping by up to
    ``overlap_m`` (less where the box is small), each of the box's full height."""
    lo, hi = (np.asarray(b, dtype=float).reshape(3) for b in box)
    edges = []
    for axis, n in ((0, nx), (1, ny)):
        if n == 1:
            edges.append([(lo[axis], hi[axis])])
            continue
        extent = hi[axis] - lo[axis]
        overlap = min(overlap_m, extent / n)
        side = (extent + (n - 1) * overlap) / n
        starts = lo[axis] + np.arange(n) * (side - overlap)
        edges.append([(s, s + side) for s in starts])
    boxes = []
    for x0, x1 in edges[0]:
        for y0, y1 in edges[1]:
            boxes.append((np.array([x0, y0, lo[2]]), np.array([x1, y1, hi[2]])))
    return boxes


def plan_tiles(box: tuple[np.ndarray, np.ndarray], *, depth: np.ndarray, K: np.ndarray,
               X_BC: np.ndarray, image_width: int, image_height: int,
               max_mm_per_pixel: float | None = MAX_MM_PER_PIXEL,
               overlap_m: float = TILE_OVERLAP_M) -> list[Tile]:
    """The fewest tiles of ``box`` (min, max in frame B, the camera's pose X_BC) whose crops
    are each at most ``max_mm_per_pixel`` per input pixel (None: the box as one tile).
    Tiles are added along the axis whose tiles are longer, up to
    ``MAX_TILES_PER_AXIS``; a tile that does not project into the image is dropped."""
    nx = ny = 1
    lo, hi = (np.asarray(b, dtype=float).reshape(3) for b in box)
    while True:
        tiles = []
        for tile_box in _split((lo, hi), nx, ny, overlap_m):
            try:
                crop = compute_crop(K=K, X_WC=X_BC, workspace_min_W=tile_box[0],
                                    workspace_max_W=tile_box[1], image_width=image_width,
                                    image_height=image_height)
            except ValueError:  # outside the image
                continue
            tiles.append(Tile(box=tile_box, crop=crop))
        if max_mm_per_pixel is None or not tiles:
            return tiles
        coarsest = max(input_scale_mm(t.crop, depth=depth, K=K) for t in tiles)
        if not coarsest > max_mm_per_pixel or coarsest == float("inf"):
            return tiles
        grow_x = (hi[0] - lo[0]) / nx >= (hi[1] - lo[1]) / ny
        if grow_x and nx < MAX_TILES_PER_AXIS:
            nx += 1
        elif ny < MAX_TILES_PER_AXIS:
            ny += 1
        elif nx < MAX_TILES_PER_AXIS:
            nx += 1
        else:
            return tiles


def merge_candidates(per_tile: list[list[SuctionCandidate]], *, k: int,
                     nms_radius_m: float) -> list[SuctionCandidate]:
    """The best k of all tiles' candidates, none within ``nms_radius_m`` of a better one
    (the same point seen by two overlapping tiles is offered once)."""
    merged: list[SuctionCandidate] = []
    for candidate in sort_candidates([c for tile in per_tile for c in tile]):
        if len(merged) >= k:
            break
        if all(np.linalg.norm(candidate.p_W - kept.p_W) >= nms_radius_m for kept in merged):
            merged.append(candidate)
    return merged


def tile_maps(infer: Callable[[torch.Tensor], torch.Tensor], tiles: list[Tile], *,
              rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, X_BC: np.ndarray,
              mode: str, points: str) -> list[np.ndarray]:
    """Each tile's 64x64 probability map: the tiles encoded and run as one batch through
    ``infer`` (a (N, C, 128, 128) tensor to (N, 1, 64, 64) probabilities)."""
    if not tiles:
        return []
    x = np.stack([encode(rgb, depth, mode=mode, K=K, X_WC=X_BC, workspace_min_W=t.box[0],
                         workspace_max_W=t.box[1], crop=t.crop, points=points)[0]
                  for t in tiles])
    with torch.inference_mode():
        prob = infer(torch.from_numpy(x))
    return [p[0] for p in prob.float().cpu().numpy()]


def tile_candidates(maps: list[np.ndarray], tiles: list[Tile], *, depth: np.ndarray,
                    K: np.ndarray, X_BC: np.ndarray, k: int, nms_radius_m: float,
                    **select: object) -> list[SuctionCandidate]:
    """The best k candidates over all tiles (frame B): each tile's own, from its map and
    within its box (:func:`perception.postprocess.select_candidates` with ``select``'s
    other settings), merged by :func:`merge_candidates`."""
    per_tile = [select_candidates(prob, crop=t.crop, depth=depth, K=K, X_WC=X_BC, k=k,
                                  nms_radius_m=nms_radius_m, workspace=t.box, **select)
                for prob, t in zip(maps, tiles, strict=True)]
    return merge_candidates(per_tile, k=k, nms_radius_m=nms_radius_m)


def _widened(scene: dict, factor: float) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = scene["workspace_min_W"].copy(), scene["workspace_max_W"].copy()
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    lo[:2], hi[:2] = centre[:2] - factor * half[:2], centre[:2] + factor * half[:2]
    return lo, hi


def _first_candidate_hits(scene: dict, box: tuple[np.ndarray, np.ndarray], *, infer,
                          mode: str, points: str, max_mm_per_pixel: float | None
                          ) -> tuple[bool, int]:
    """(the first candidate, no seal check, lands on a graspable pixel; tiles used)."""
    height, width = scene["rgb"].shape[:2]
    tiles = plan_tiles(box, depth=scene["depth"], K=scene["K"], X_BC=scene["X_WC"],
                       image_width=width, image_height=height,
                       max_mm_per_pixel=max_mm_per_pixel)
    maps = tile_maps(infer, tiles, rgb=scene["rgb"], depth=scene["depth"], K=scene["K"],
                     X_BC=scene["X_WC"], mode=mode, points=points)
    first = tile_candidates(maps, tiles, depth=scene["depth"], K=scene["K"],
                            X_BC=scene["X_WC"], k=1, nms_radius_m=0.03, cup_radius_m=0.01)
    if not first:
        return False, len(tiles)
    u, v = first[0].pixel
    return bool(scene["mask"][v, u] > 0), len(tiles)


@cli_entry
def main(argv: list[str] | None = None) -> int:
    """Prints datasets' input scales; with --weights, the first candidate's top-1 with the
    workspace box widened, as one crop and tiled."""
    parser = argparse.ArgumentParser(prog="python -m perception.tiling",
                                     description=main.__doc__.split("\n")[0])
    parser.add_argument("--data", nargs="+", required=True, help="dataset directories")
    parser.add_argument("--splits", nargs="+", default=["train", "val", "test"])
    parser.add_argument("--scenes", type=int, default=80, help="per dataset, at most")
    parser.add_argument("--weights", help="also score this model's first candidate")
    parser.add_argument("--widen", type=float, nargs="+", default=[1.0, 1.5, 2.0],
                        help="factors the box's x-y extent is widened by (> 0)")
    args = parser.parse_args(argv)
    if args.scenes < 1:
        raise PerceptionError(f"expected at least 1, got {args.scenes}", key="--scenes")
    if not all(np.isfinite(f) and f > 0 for f in args.widen):
        raise PerceptionError(f"expected factors > 0, got {args.widen}", key="--widen")
    jobs = []
    for data in args.data:
        entries = [e for split in args.splits for e in split_entries(data, split)]
        if not entries:
            raise PerceptionError(f"expected a scene in the splits {args.splits}",
                                  path=str(Path(data) / "index.json"), key="--splits")
        jobs += [(data, entry) for entry in entries[:args.scenes]]
    model = None
    if args.weights:
        model, mode, meta = load_weights(args.weights)
        infer, points = prepare_for_inference(model, "auto"), points_encoding(meta)
    scales = []
    hits = {(f, tiled): [] for f in args.widen for tiled in (False, True)}
    tile_counts = {f: [] for f in args.widen}
    for data, entry in jobs:  # one scene in memory at a time
        scene = load_scene(data, entry)
        height, width = scene["rgb"].shape[:2]
        scales.append(input_scale_mm(compute_crop(
            K=scene["K"], X_WC=scene["X_WC"], workspace_min_W=scene["workspace_min_W"],
            workspace_max_W=scene["workspace_max_W"], image_width=width,
            image_height=height), depth=scene["depth"], K=scene["K"]))
        for factor in args.widen if model is not None else ():
            for tiled in (False, True):
                hit, count = _first_candidate_hits(
                    scene, _widened(scene, factor), infer=infer, mode=mode, points=points,
                    max_mm_per_pixel=MAX_MM_PER_PIXEL if tiled else None)
                hits[factor, tiled].append(hit)
                if tiled:
                    tile_counts[factor].append(count)
    print(f"{len(jobs)} scenes: mm per input pixel 5th / 50th / 95th percentile "
          + " / ".join(f"{v:.2f}" for v in np.percentile(scales, [5, 50, 95])))
    for factor in args.widen if model is not None else ():
        print(f"widened x{factor:g}: first candidate on a graspable pixel, one crop "
              f"{np.mean(hits[factor, False]):.3f}, tiled {np.mean(hits[factor, True]):.3f} "
              f"({np.mean(tile_counts[factor]):.1f} tiles a scene)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
