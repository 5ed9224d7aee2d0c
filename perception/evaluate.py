"""Evaluates suction U-nets on a dataset's test split, as in Shao & Hu's Tables 2 and 3.

    python -m perception.evaluate --data DIR [DIR ...] --weights FILE [FILE ...] --out DIR

With several dataset directories, their test splits are pooled.

Writes ``metrics.json``, ``metrics.md`` and ``pr_curves.png`` (the paper's
Figs. 3-4: precision-recall without and with the Gaussian) to DIR.

Everything is measured on the 64x64 network output against the graspable
mask cropped and resized (nearest) to 64x64, i.e. the training target.

Eq. 4 of the paper, Prec = num(pred >= threshold) / num(label = 1), is
ambiguous (as written it is neither a precision nor bounded by 1). We use
the standard precision of the thresholded map:

    precision(t) = #(pred >= t AND label = 1) / #(pred >= t)

where pred is the min-max-normalised map of one image (raw, Table 2, or
smoothed by eq. 3's Gaussian first, Table 3). It is computed per image and
averaged over the images that select at least one pixel ("per-image",
the headline number), and also pooled over all pixels of all images
("pooled"). Also reported, as Zeng et al. score suction maps: top-1
precision (is the map's best pixel on a graspable label; the mask is not
dilated) and top-1% precision (the fraction of the best 1% of pixels that
are graspable), each without and with the Gaussian.

Per object family (from each scene's ``objects_json``), with the Gaussian:
``top1_within`` is the top-1 precision of the map restricted to that family's
pixels, over the images where the family has graspable pixels (would the best
point on a box be a good one?), and ``top1_landing`` is the precision of the
images whose overall top-1 lands on that family (how often an offer on that
family fails), with the number of images each rests on.

As the detector runs (``candidates``): the first candidate that
:func:`perception.postprocess.select_candidates` offers from the full-size
depth (a 20 mm cup, a ``min_score`` of 0.05: the station's U-net offers from
0.3), without and with the seal check (:mod:`perception.seal_check`, the
station's: the gripper's 20 mm curvature limit and 2 mm lip gap, with the
station's margins or ``--seal-curvature-margin`` and ``--seal-lip-gap-margin``):
the share of
images whose first candidate is on a graspable pixel (none offered counts as
a miss), the share with none, and per family of the object it lands on.

``object_recall``: of the objects with a graspable cell, the share whose best graspable
cell scores at least the station's floor (0.3, the U-net's ``detector.min_score``) with
the Gaussian, overall, per family and per kind (``procedural/puck``). Top-1 scores each
image's best object only; this scores every object, so the ones the map barely marks,
which an episode leaves in the tote when nothing else is offered, show here.

With several dataset directories, ``datasets`` scores each one on its own too:
top-1 and precision at 0.98 with the Gaussian, and the first candidate with the
seal check. Scored on sets of one object family each (``station.datagen.dataset
--families NAME``), these are the per-family figures of scenes of that family.
"""

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np
import torch

from perception.encoding import (
    SPLITS,
    PerceptionError,
    encode_mask,
    encode_scene,
    load_scene,
    points_encoding,
    split_entries,
)
from perception.errors import UserError, cli_entry
from perception.postprocess import select_candidates, suction_map
from perception.scene_files import object_family
from perception.seal_check import (
    BOUND_SIGMAS,
    CURVATURE_MARGIN,
    CURVATURE_PATCH,
    LIP_GAP_MARGIN,
    SealCheck,
    gripper_seal_check,
)
from perception.unet import SuctionUNet, load_weights

THRESHOLDS = (0.98, 0.85)
PR_THRESHOLDS = np.round(np.linspace(0.0, 1.0, 101), 4)
PAPER_TABLES = {  # Shao & Hu, Tables 2 (no Gaussian) and 3 (Gaussian), by threshold
    "raw": {0.98: {"rgb": 0.7597, "rgbd": 0.7643, "rgbpoints": 0.8046},
            0.85: {"rgb": 0.6157, "rgbd": 0.6960, "rgbpoints": 0.7134}},
    "gaussian": {0.98: {"rgb": 0.7853, "rgbd": 0.8110, "rgbpoints": 0.9574},
                 0.85: {"rgb": 0.5970, "rgbd": 0.6717, "rgbpoints": 0.7489}},
}
PAPER_MODES = ("rgb", "rgbd", "rgbpoints")  # the three inputs of the paper's tables
MODE_TITLES = {"rgb": "RGB", "rgbd": "RGB-D", "rgbpoints": "RGB-Points",
               "rgbpoints_curvature": "RGB-Points-curvature"}
CUP_RADIUS_M = 0.01
MIN_SCORE = 0.05  # the lowest score offered (the station offers the U-net's from 0.3, see
# station.sources.MIN_SCORE; the measures here keep 0.05, as they were first reported)
STATION_FLOOR = 0.3  # the station's detector.min_score for the U-net (station.sources.MIN_SCORE)
# The station's check for its 20 mm cup at its default margins: the curvature limit and
# the lip gap (perception.seal_check.gripper_seal_check).
STATION_SEAL_CHECK = gripper_seal_check(CURVATURE_MARGIN, LIP_GAP_MARGIN,
                                        cup_radius_m=CUP_RADIUS_M)


def threshold_precision(maps: np.ndarray, masks: np.ndarray, threshold: float) -> dict:
    """Precision of ``maps >= threshold`` against ``masks`` (N, H, W): per image and pooled."""
    selected = maps >= threshold
    positive = masks.astype(bool)
    n_selected = selected.reshape(len(maps), -1).sum(axis=1)
    n_hits = (selected & positive).reshape(len(maps), -1).sum(axis=1)
    used = n_selected > 0
    per_image = (n_hits[used] / n_selected[used]).tolist()
    return {"per_image": float(np.mean(per_image)) if per_image else None,
            "pooled": float(n_hits.sum() / n_selected.sum()) if n_selected.sum() else None,
            "images_with_selection": int(used.sum()), "images": len(maps)}


def top1_precision(maps: np.ndarray, masks: np.ndarray) -> float:
    """Fraction of images whose maximum pixel is graspable."""
    flat = maps.reshape(len(maps), -1)
    best = np.argmax(flat, axis=1)
    return float(np.mean(masks.reshape(len(maps), -1)[np.arange(len(maps)), best] > 0))


def top_fraction_precision(maps: np.ndarray, masks: np.ndarray, fraction: float = 0.01) -> float:
    """Mean over images of the graspable fraction of each image's best ``fraction`` of pixels."""
    flat = maps.reshape(len(maps), -1)
    n = max(1, math.ceil(fraction * flat.shape[1]))
    best = np.argsort(-flat, axis=1, kind="stable")[:, :n]
    labels = masks.reshape(len(maps), -1)
    return float(np.mean(np.take_along_axis(labels, best, axis=1) > 0))


def pr_curve(maps: np.ndarray, masks: np.ndarray,
             thresholds: np.ndarray = PR_THRESHOLDS) -> dict:
    """Pooled precision and recall of ``maps >= t`` for each threshold t."""
    positive = masks.astype(bool).ravel()
    values = maps.ravel()
    precision, recall = [], []
    for t in thresholds:
        selected = values >= t
        hits = int(np.count_nonzero(selected & positive))
        n_sel = int(np.count_nonzero(selected))
        precision.append(hits / n_sel if n_sel else None)
        recall.append(hits / max(int(positive.sum()), 1))
    return {"thresholds": [float(t) for t in thresholds], "precision": precision,
            "recall": recall}


def predict(model: SuctionUNet, x: np.ndarray, *, batch_size: int = 8,
            dihedral: bool = False) -> np.ndarray:
    """Probabilities (N, 64, 64) for encoded inputs (N, C, 128, 128).

    ``dihedral``: test-time augmentation, the mean of the maps of the 8 flips and quarter
    turns that training augments with (each map turned back), so 8 passes an image.
    """
    out = []
    with torch.inference_mode():
        for start in range(0, len(x), batch_size):
            batch = torch.from_numpy(x[start:start + batch_size])
            out.append((_dihedral_mean(model, batch) if dihedral else model(batch))[:, 0]
                       .numpy())
    return np.concatenate(out) if out else np.zeros((0, 64, 64), dtype=np.float32)


def _dihedral_mean(model: SuctionUNet, batch: torch.Tensor) -> torch.Tensor:
    total = 0
    for turns in range(4):
        for flip in (False, True):
            x = torch.rot90(batch, turns, (-2, -1))
            y = model(torch.flip(x, (-1,)) if flip else x)
            total = total + torch.rot90(torch.flip(y, (-1,)) if flip else y, -turns, (-2, -1))
    return total / 8


def score_maps(prob: np.ndarray, masks: np.ndarray) -> dict:
    """All metrics of one model's probabilities against the 64x64 masks."""
    result = {}
    for name, gaussian in (("raw", False), ("gaussian", True)):
        maps = np.stack([suction_map(p, gaussian=gaussian) for p in prob])
        result[name] = {
            "threshold_precision": {f"{t:g}": threshold_precision(maps, masks, t)
                                    for t in THRESHOLDS},
            "top1": top1_precision(maps, masks),
            "top1pct": top_fraction_precision(maps, masks, 0.01),
            "pr_curve": pr_curve(maps, masks),
        }
    return result


def family_map(object_cells: np.ndarray, family_of_body: dict[int, str]
               ) -> tuple[np.ndarray, list[str]]:
    """(64x64 int map of each cell's object family index, -1 off objects; family names),
    from the 64x64 map of label values and each object's family by its label value."""
    out = np.full(object_cells.shape, -1, dtype=np.int32)
    names = sorted(set(family_of_body.values()))
    for body, family in family_of_body.items():
        out[object_cells == body] = names.index(family)
    return out, names


def _load_test(data_dirs: list[str], mode: str, points: str,
               splits: tuple[str, ...] = ("test",)) -> tuple[np.ndarray, np.ndarray,
                                                              list[np.ndarray], list[dict]]:
    """Encoded test inputs, 64x64 targets, per-image 64x64 family-name maps, and what
    candidate selection needs of each scene (full-size depth, mask and families)."""
    xs, masks, families, views = [], [], [], []
    for data_dir in data_dirs:
        entries = [e for split in splits for e in split_entries(data_dir, split)]
        if not entries:
            raise PerceptionError(f"expected at least one scene with split in {list(splits)}",
                                  path=str(Path(data_dir) / "index.json"))
        for entry in entries:
            scene = load_scene(data_dir, entry)
            x, target, crop = encode_scene(scene, mode, points=points)
            specs = _specs_of_bodies(scene)
            object_cells = encode_mask(scene["label"].astype(np.int32), crop)
            family_of_body = {b: object_family(spec) for b, spec in specs.items()}
            index_map, names = family_map(object_cells, family_of_body)
            xs.append(x)
            masks.append(target)
            families.append(np.array([""] + names, dtype=object)[index_map + 1])
            views.append({"crop": crop, "depth": scene["depth"], "K": scene["K"],
                          "scene": entry.get("id", ""),
                          "object_cells": object_cells,
                          "X_WC": scene["X_WC"], "mask": scene["mask"],
                          "workspace": (scene["workspace_min_W"], scene["workspace_max_W"]),
                          "family_of_body": family_of_body,
                          "spec_of_body": specs,
                          "label": scene["label"], "dataset": str(data_dir)})
    return np.stack(xs), np.stack(masks), families, views


def _specs_of_bodies(scene: dict[str, np.ndarray]) -> dict[int, dict]:
    """Each clutter object's spec (from the scene's ``objects_json``) by its label value."""
    if "objects_json" not in scene:
        return {}
    specs = json.loads(str(scene["objects_json"]))
    bodies = scene["object_specs"][:, 3].astype(int)
    return {int(b): spec for spec, b in zip(specs, bodies, strict=True)}


_SUMMARY_KEYS = ("kind", "radius", "length", "sides", "semi_axes", "extents")


def object_summary(spec: dict | None) -> dict | None:
    """An object's name, kind and sizes (m) from its spec, for a miss record: which object
    the map preferred (colours, masses and mesh data left out)."""
    if spec is None:
        return None
    return {"name": spec.get("name"), **{k: spec[k] for k in _SUMMARY_KEYS if k in spec}}


def candidate_scores(prob: np.ndarray, views: list[dict],
                     seal_check: SealCheck | None) -> dict:
    """The detector's first candidate per image: on a graspable pixel, none offered, and
    per family of the object it lands on."""
    return summarise_candidates(first_candidates(prob, views, seal_check))


def first_candidates(prob: np.ndarray, views: list[dict],
                     seal_check: SealCheck | None) -> list[tuple[bool, str | None]]:
    """Per image: (its first candidate is on a graspable pixel, the family of the object it
    lands on, or None when none is offered)."""
    result = []
    for p, view in zip(prob, views, strict=True):
        chosen = select_candidates(p, crop=view["crop"], depth=view["depth"], K=view["K"],
                                   X_WC=view["X_WC"], cup_radius_m=CUP_RADIUS_M, k=1,
                                   workspace=view["workspace"], min_score=MIN_SCORE,
                                   seal_check=seal_check)
        if not chosen:
            result.append((False, None))
            continue
        u, v = chosen[0].pixel
        result.append((bool(view["mask"][v, u] > 0),
                       view["family_of_body"].get(int(view["label"][v, u]), "none")))
    return result


def summarise_candidates(firsts: list[tuple[bool, str | None]]) -> dict:
    """:func:`candidate_scores` from :func:`first_candidates`."""
    by_family: dict[str, list[bool]] = {}
    for hit, family in firsts:
        if family is not None:
            by_family.setdefault(family, []).append(hit)
    return {"top1": float(np.mean([hit for hit, _ in firsts])) if firsts else None,
            "empty": sum(family is None for _, family in firsts) / max(len(firsts), 1),
            "families": {name: {"top1_landing": float(np.mean(h)), "images": len(h)}
                         for name, h in sorted(by_family.items())}}


def family_scores(maps: np.ndarray, masks: np.ndarray, families: list[np.ndarray]) -> dict:
    """Per family: top-1 within its pixels and the precision of top-1s landing on it."""
    names = sorted({str(n) for f in families for n in np.unique(f) if n})
    result = {}
    for name in names:
        within, landing = [], []
        for prob, mask, family in zip(maps, masks, families, strict=True):
            mine = family == name
            if np.any(mine & (mask > 0)):
                best = np.argmax(np.where(mine, prob, -np.inf))
                within.append(bool(mask.ravel()[best] > 0))
            top = np.argmax(prob)
            if mine.ravel()[top]:
                landing.append(bool(mask.ravel()[top] > 0))
        result[name] = {"top1_within": float(np.mean(within)) if within else None,
                        "images_within": len(within),
                        "top1_landing": float(np.mean(landing)) if landing else None,
                        "images_landing": len(landing)}
    return result


MISS_KINDS = ("beside_a_graspable_patch", "object_without_one", "off_objects")


def top1_misses(gaussian_maps: np.ndarray, masks: np.ndarray, views: list[dict]) -> dict:
    """Where the map's top-1 (with the Gaussian) lands when it misses: on an object beside a
    graspable patch of that same object (with the distance in cells to it), on an object
    with no graspable cell at all, or off every object (the tote, the table). Counts per
    kind, and one record per miss: dataset, scene, cell and score, the object there (name
    and sizes), and the best-scored graspable cell with its score and object, the one the
    map ranked lower."""
    records = []
    for prob, mask, view in zip(gaussian_maps, masks, views, strict=True):
        row, col = np.unravel_index(int(np.argmax(prob)), prob.shape)
        if mask[row, col] > 0:
            continue
        cells = view["object_cells"]
        body = int(cells[row, col])
        specs = view.get("spec_of_body", {})
        best = None
        if np.any(mask > 0):
            b_row, b_col = np.unravel_index(int(np.argmax(np.where(mask > 0, prob, -np.inf))),
                                            prob.shape)
            best = {"cell": [int(b_row), int(b_col)], "score": float(prob[b_row, b_col]),
                    "object": object_summary(specs.get(int(cells[b_row, b_col])))}
        own = np.argwhere((cells == body) & (mask > 0)) if body >= 0 else np.empty((0, 2))
        if body < 0:
            kind, distance = "off_objects", None
        elif len(own):
            kind = "beside_a_graspable_patch"
            distance = float(np.min(np.hypot(own[:, 0] - row, own[:, 1] - col)))
        else:
            kind, distance = "object_without_one", None
        records.append({"dataset": Path(view["dataset"]).name, "scene": view["scene"],
                        "cell": [int(row), int(col)], "kind": kind,
                        "family": view["family_of_body"].get(body) if body >= 0 else None,
                        "cells_to_patch": distance, "score": float(prob[row, col]),
                        "object": object_summary(specs.get(body)),
                        "best_graspable": best})
    near = [r["cells_to_patch"] for r in records if r["cells_to_patch"] is not None]
    return {"images": len(masks), "misses": len(records),
            "kinds": {kind: sum(r["kind"] == kind for r in records) for kind in MISS_KINDS},
            "within_2_cells": sum(d <= 2 for d in near), "records": records}


def object_recall(gaussian_maps: np.ndarray, masks: np.ndarray, views: list[dict], *,
                  floor: float = STATION_FLOOR) -> dict:
    """Of the objects with a graspable cell, the share whose best graspable cell scores at
    least ``floor`` (the station's ``detector.min_score``): what the map would still offer
    of each object once the ones it ranks higher are gone. Top-1 scores the best object of
    an image only; this scores every one, so a family the map barely marks (the last objects
    an episode leaves) shows here. Overall, per family and per kind of the families that
    have kinds ("procedural/puck"), with the objects each rests on."""
    found: dict[str, list[bool]] = {}
    by_kind: dict[str, list[bool]] = {}
    for prob, mask, view in zip(gaussian_maps, masks, views, strict=True):
        cells = view["object_cells"]
        graspable = mask > 0
        for body in np.unique(cells[graspable]):
            if body < 0:
                continue
            offered = float(prob[graspable & (cells == body)].max()) >= floor
            family = view["family_of_body"].get(int(body), "none")
            found.setdefault(family, []).append(offered)
            kind = (view.get("spec_of_body", {}).get(int(body)) or {}).get("kind")
            if kind:
                by_kind.setdefault(f"{family}/{kind}", []).append(offered)
    every = [hit for hits in found.values() for hit in hits]

    def shares(table: dict[str, list[bool]]) -> dict:
        return {name: {"objects": len(h), "recall": float(np.mean(h))}
                for name, h in sorted(table.items())}

    return {"floor": floor, "objects": len(every),
            "recall": float(np.mean(every)) if every else None,
            "families": shares(found), "kinds": shares(by_kind)}


def dataset_scores(gaussian_maps: np.ndarray, masks: np.ndarray, views: list[dict],
                   checked: list[tuple[bool, str | None]]) -> dict:
    """Per dataset directory: top-1 and precision at 0.98 with the Gaussian, and the first
    candidate with the seal check (``checked``, from :func:`first_candidates`), on that
    directory's images alone."""
    result = {}
    for name in dict.fromkeys(view["dataset"] for view in views):
        mine = np.array([view["dataset"] == name for view in views])
        candidates = summarise_candidates([c for c, keep in zip(checked, mine, strict=True)
                                           if keep])
        result[name] = {"images": int(mine.sum()),
                        "top1": top1_precision(gaussian_maps[mine], masks[mine]),
                        "precision_0.98": threshold_precision(gaussian_maps[mine], masks[mine],
                                                              0.98)["per_image"],
                        "candidate_top1": candidates["top1"],
                        "candidate_empty": candidates["empty"]}
    return result


def evaluate(*, data: str | list[str], weights: list[str], out: str, batch_size: int = 8,
             splits: tuple[str, ...] = ("test",), dihedral: bool = False,
             seal_check: SealCheck = STATION_SEAL_CHECK) -> dict:
    """Scores every weights file on the test split (or ``splits``: "all" of a dataset no
    model trained on) and writes the reports; returns the JSON. ``dihedral``: with
    test-time augmentation (see :func:`predict`); ``seal_check``: the check the first
    candidates are scored with."""
    splits = SPLITS if "all" in splits else tuple(splits)
    data_dirs = [data] if isinstance(data, str | Path) else list(data)
    cache: dict[tuple[str, str], tuple] = {}
    models = []
    for path in weights:
        model, mode, meta = load_weights(path)
        key = (mode, points_encoding(meta))
        if key not in cache:
            cache[key] = _load_test(data_dirs, *key, splits=splits)
        x, masks, families, views = cache[key]
        prob = predict(model, x, batch_size=batch_size, dihedral=dihedral)
        checked = first_candidates(prob, views, seal_check)
        candidates = {"unchecked": candidate_scores(prob, views, None),
                      "seal_check": summarise_candidates(checked)}
        gaussian_maps = np.stack([suction_map(p, gaussian=True) for p in prob])
        models.append({"weights": str(path), "name": _model_name(path, weights), "mode": mode,
                       "width": model.width, "points": key[1], "meta": meta,
                       "images": len(x), **score_maps(prob, masks),
                       "families": family_scores(gaussian_maps, masks, families),
                       "datasets": dataset_scores(gaussian_maps, masks, views, checked),
                       "top1_misses": top1_misses(gaussian_maps, masks, views),
                       "object_recall": object_recall(gaussian_maps, masks, views),
                       "candidates": candidates})
    data = ", ".join(str(d) for d in data_dirs)
    report = {"data": str(data), "split": "+".join(splits), "thresholds": list(THRESHOLDS),
              "test_time_augmentation": "dihedral" if dihedral else None,
              "seal_check": dataclasses.asdict(seal_check),
              "definition": "precision = #(pred >= t AND label = 1) / #(pred >= t) on the "
                            "min-max-normalised 64x64 map; per_image = mean over images that "
                            "select a pixel, pooled = over all pixels",
              "paper": {k: {f"{t:g}": v for t, v in table.items()}
                        for k, table in PAPER_TABLES.items()},
              "models": models}
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "metrics.json").write_text(json.dumps(report, indent=1))
    (out_dir / "metrics.md").write_text(markdown_report(report))
    plot_pr_curves(models, out_dir / "pr_curves.png")
    return report


def _model_name(path: str | Path, weights: list[str]) -> str:
    """A weights file's name in the reports: its file name, with its folder where another
    of the weights has the same file name (``members/seed0.pt`` and ``m9/seed0.pt``)."""
    name = Path(path).name
    if sum(Path(other).name == name for other in weights) > 1:
        return f"{Path(path).parent.name}/{name}"
    return name


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.4f}"


def _seal_check_words(check: dict | None) -> str:
    """The seal check's limits, in words (reports written before it was recorded: unknown)."""
    if not check:
        return "not recorded"
    tests = [f"curvature radius at least {check['min_radius_m'] * 1000:.1f} mm"
             if check["min_radius_m"] else "no curvature test",
             f"lip gap at most {check['max_lip_gap_m'] * 1000:.2f} mm"
             if check["max_lip_gap_m"] else "no lip-gap test"]
    if "curvature_patch" in check and (check["min_radius_m"] or check["max_lip_gap_m"]):
        tests.append(f"the curvature fitted over {check['curvature_patch']:g} cup radii")
    limits = [f"{check[key] * 1000:{spec}} mm" for key, spec in
              (("bound_min_radius_m", ".1f"), ("bound_max_lip_gap_m", ".2f"))
              if check.get(key)]
    if check.get("bound_sigmas") and limits:
        tests.append(f"and the fitted curvatures {check['bound_sigmas']:g} standard errors "
                     f"tighter within {' and '.join(limits)}")
    return ", ".join(tests)


def markdown_report(report: dict) -> str:
    """Tables 2 and 3 (ours beside the paper's) and the top-1 / top-1% table."""
    models = report["models"]
    n = models[0]["images"] if models else 0
    heads = [f"{MODE_TITLES[m['mode']]} ({m['name']})" for m in models]
    split = report.get("split", "test")
    lines = [f"# Suction-region precision on the {split} split ({n} images)", "",
             f"Data: {report.get('data')}."
             + (" Maps with test-time augmentation (the mean over 8 flips and quarter "
                "turns)." if report.get("test_time_augmentation") else ""), "",
             "precision = #(pred >= t AND label = 1) / #(pred >= t) on each image's "
             "min-max-normalised 64x64 map, averaged over images (pooled over all pixels in "
             "brackets); the paper's eq. 4 is ambiguous, this is the standard precision.", ""]
    for key, title in (("raw", "Table 2: different inputs (no Gaussian)"),
                       ("gaussian", "Table 3: with the Gaussian filter (eq. 3)")):
        paper_heads = [f"paper {MODE_TITLES[m]}" for m in PAPER_MODES]
        lines += [f"## {title}", "", "| Threshold | " + " | ".join(heads + paper_heads) + " |",
                  "|---" * (1 + len(heads) + len(paper_heads)) + "|"]
        for t in THRESHOLDS:
            cells = []
            for m in models:
                tp = m[key]["threshold_precision"][f"{t:g}"]
                cells.append(f"{_fmt(tp['per_image'])} ({_fmt(tp['pooled'])})")
            cells += [f"{PAPER_TABLES[key][t][mode]:.4f}" for mode in PAPER_MODES]
            lines.append(f"| {t:g} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["## Top-1 and top-1% precision (as Zeng et al.)", "",
              "| model | top-1 | top-1 (Gaussian) | top-1% | top-1% (Gaussian) |",
              "|---|---|---|---|---|"]
    for head, m in zip(heads, models, strict=True):
        lines.append(f"| {head} | {m['raw']['top1']:.4f} | {m['gaussian']['top1']:.4f} | "
                     f"{m['raw']['top1pct']:.4f} | {m['gaussian']['top1pct']:.4f} |")
    names = sorted({f for m in models for f in m.get("families", {})})
    if names:
        lines += ["", "## Per object family (with the Gaussian)", "",
                  "top-1 within: the best pixel on that family's objects is graspable, over "
                  "the images where it has graspable pixels; top-1 landing: the image's best "
                  "pixel is graspable, over the images where it lands on that family. "
                  "Images in brackets.", "",
                  "| model | " + " | ".join(f"{n} within | {n} landing" for n in names) + " |",
                  "|---" * (1 + 2 * len(names)) + "|"]
        for head, m in zip(heads, models, strict=True):
            cells = []
            for n in names:
                f = m["families"].get(n, {})
                cells.append(f"{_fmt(f.get('top1_within'))} ({f.get('images_within', 0)})")
                cells.append(f"{_fmt(f.get('top1_landing'))} ({f.get('images_landing', 0)})")
            lines.append(f"| {head} | " + " | ".join(cells) + " |")
    if models and "candidates" in models[0]:
        lines += ["", "## The detector's first candidate (full-size depth, 20 mm cup)", "",
                  "On a graspable pixel, over all images (none offered is a miss); in "
                  "brackets the share of images with none. Per family: over the images "
                  "whose first candidate lands on it. The seal check: "
                  f"{_seal_check_words(report.get('seal_check'))}.", "",
                  "| model | post-processing | top-1 | per family |", "|---|---|---|---|"]
        for head, m in zip(heads, models, strict=True):
            for kind, title in (("unchecked", "map only"), ("seal_check", "seal check")):
                c = m["candidates"][kind]
                fams = ", ".join(f"{n} {_fmt(f['top1_landing'])} ({f['images']})"
                                 for n, f in c["families"].items())
                lines.append(f"| {head} | {title} | {_fmt(c['top1'])} ({c['empty']:.2f}) "
                             f"| {fams} |")
    if models and "top1_misses" in models[0]:
        lines += ["", "## Where top-1 misses (with the Gaussian)", "",
                  "A miss's best cell lies on an object beside a graspable patch of that same "
                  "object (in brackets: within 2 cells of it), on an object with no graspable "
                  "cell, or off every object. "
                  "Each miss is listed in metrics.json, with the object it lands on (name "
                  "and sizes) and the best-scored graspable cell the map ranked under it.", "",
                  "| model | misses | beside a graspable patch (within 2 cells) | on an object "
                  "without one | off objects |", "|---|---|---|---|---|"]
        for head, m in zip(heads, models, strict=True):
            t = m["top1_misses"]
            k = t["kinds"]
            lines.append(f"| {head} | {t['misses']} of {t['images']} | "
                         f"{k['beside_a_graspable_patch']} ({t['within_2_cells']}) | "
                         f"{k['object_without_one']} | {k['off_objects']} |")
    if models and "object_recall" in models[0]:
        floor = models[0]["object_recall"]["floor"]
        lines += ["", f"## Graspable objects the map offers at the station's floor ({floor:g})", "",
                  "Of the objects with a graspable cell, the share whose best graspable cell "
                  f"scores at least {floor:g} with the Gaussian (the station's U-net "
                  "`detector.min_score`): what the map still offers once the objects it ranks "
                  "higher are picked. In brackets the objects each share rests on.", "",
                  "| model | all | per family |", "|---|---|---|"]
        for head, m in zip(heads, models, strict=True):
            r = m["object_recall"]
            fams = ", ".join(f"{n} {_fmt(f['recall'])} ({f['objects']})"
                             for n, f in {**r["families"], **r.get("kinds", {})}.items())
            lines.append(f"| {head} | {_fmt(r['recall'])} ({r['objects']}) | {fams} |")
    if models and len(models[0].get("datasets", {})) > 1:
        lines += ["", "## Per dataset (with the Gaussian)", "",
                  "Each directory's images alone: top-1, precision at 0.98, and the first "
                  "candidate with the seal check (in brackets the share with none).", "",
                  "| dataset | images | " + " | ".join(
                      f"{h}: top-1 | precision 0.98 | candidate" for h in heads) + " |",
                  "|---" * (2 + 3 * len(heads)) + "|"]
        for name in models[0]["datasets"]:
            cells = []
            for m in models:
                d = m["datasets"][name]
                cells += [_fmt(d["top1"]), _fmt(d["precision_0.98"]),
                          f"{_fmt(d['candidate_top1'])} ({d['candidate_empty']:.2f})"]
            lines.append(f"| {Path(name).name} | {models[0]['datasets'][name]['images']} | "
                         + " | ".join(cells) + " |")
    lines += ["", "Precision-recall curves: `pr_curves.png`.", ""]
    return "\n".join(lines)


def plot_pr_curves(models: list[dict], path: Path) -> None:
    """Precision against recall, without (Fig. 3) and with (Fig. 4) the Gaussian."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2), sharey=True)
    for ax, key, title in ((axes[0], "raw", "Different inputs (Fig. 3)"),
                           (axes[1], "gaussian", "With Gaussian filter (Fig. 4)")):
        for m in models:
            curve = m[key]["pr_curve"]
            pairs = [(r, p) for r, p in zip(curve["recall"], curve["precision"], strict=True)
                     if p is not None]
            if pairs:
                r, p = zip(*pairs, strict=True)
                ax.plot(r, p, label=f"{MODE_TITLES[m['mode']]} ({m['name']})")
        ax.set_title(title)
        ax.set_xlabel("recall")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower left", fontsize=8)
    axes[0].set_ylabel("precision")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


@cli_entry
def main(argv: list[str] | None = None) -> int:
    """CLI entry point; a user error prints one line and returns 2."""
    parser = argparse.ArgumentParser(prog="python -m perception.evaluate",
                                     description="Tables 2 and 3 on the test split.")
    parser.add_argument("--data", required=True, nargs="+",
                        help="dataset directories (index.json); their test splits are pooled")
    parser.add_argument("--weights", required=True, nargs="+", help="weights files")
    parser.add_argument("--out", required=True, help="directory for the reports")
    parser.add_argument("--splits", nargs="+", default=["test"],
                        choices=[*SPLITS, "all"],
                        help="splits to score (all: every scene, for a dataset of scenes "
                             "no model trained on)")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--test-time-augmentation", action="store_true",
                        help="score the mean map over the 8 flips and quarter turns that "
                             "training augments with (8 passes an image)")
    parser.add_argument("--seal-curvature-margin", type=float, default=CURVATURE_MARGIN,
                        help="the first candidates' seal check at this margin over the "
                             "20 mm cup's curvature limit (the station's "
                             "detector.seal_curvature_margin; 0: no curvature test)")
    parser.add_argument("--seal-lip-gap-margin", type=float, default=LIP_GAP_MARGIN,
                        help="and the 2 mm rim gap over this (detector.seal_lip_gap_margin; "
                             "0: no lip-gap test)")
    parser.add_argument("--seal-curvature-patch", type=float, default=CURVATURE_PATCH,
                        help="and the curvature fitted over this many cup radii "
                             "(detector.seal_curvature_patch)")
    parser.add_argument("--seal-bound-sigmas", type=float, default=BOUND_SIGMAS,
                        help="and the fitted curvatures this many standard errors tighter "
                             "at the gripper's own limits (detector.seal_bound_sigmas; 0: "
                             "no bound tests)")
    args = parser.parse_args(argv)
    for key, value in (("--seal-curvature-margin", args.seal_curvature_margin),
                       ("--seal-lip-gap-margin", args.seal_lip_gap_margin),
                       ("--seal-bound-sigmas", args.seal_bound_sigmas)):
        if not value >= 0:
            raise UserError(f"expected >= 0, got {value}", key=key)
    if not args.seal_curvature_patch >= 1:
        raise UserError(f"expected >= 1 (cup radii), got {args.seal_curvature_patch}",
                        key="--seal-curvature-patch")
    torch.set_num_threads(args.threads)
    evaluate(data=args.data, weights=args.weights, out=args.out, batch_size=args.batch_size,
             splits=tuple(args.splits), dihedral=args.test_time_augmentation,
             seal_check=gripper_seal_check(args.seal_curvature_margin,
                                           args.seal_lip_gap_margin,
                                           cup_radius_m=CUP_RADIUS_M,
                                           bound_sigmas=args.seal_bound_sigmas,
                                           curvature_patch=args.seal_curvature_patch))
    print((Path(args.out) / "metrics.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
