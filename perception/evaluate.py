"""Evaluates suction U-nets on a dataset's test split, as in Shao & Hu's Tables 2 and 3.

    python -m perception.evaluate --data DIR --weights FILE [FILE ...] --out DIR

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
"""

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import torch

from perception.encoding import PerceptionError, encode_scene, load_scene, split_entries
from perception.errors import cli_entry
from perception.postprocess import suction_map
from perception.unet import SuctionUNet, load_weights

THRESHOLDS = (0.98, 0.85)
PR_THRESHOLDS = np.round(np.linspace(0.0, 1.0, 101), 4)
PAPER_TABLES = {  # Shao & Hu, Tables 2 (no Gaussian) and 3 (Gaussian), by threshold
    "raw": {0.98: {"rgb": 0.7597, "rgbd": 0.7643, "rgbpoints": 0.8046},
            0.85: {"rgb": 0.6157, "rgbd": 0.6960, "rgbpoints": 0.7134}},
    "gaussian": {0.98: {"rgb": 0.7853, "rgbd": 0.8110, "rgbpoints": 0.9574},
                 0.85: {"rgb": 0.5970, "rgbd": 0.6717, "rgbpoints": 0.7489}},
}
MODE_TITLES = {"rgb": "RGB", "rgbd": "RGB-D", "rgbpoints": "RGB-Points"}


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


def predict(model: SuctionUNet, x: np.ndarray, *, batch_size: int = 8) -> np.ndarray:
    """Probabilities (N, 64, 64) for encoded inputs (N, C, 128, 128)."""
    out = []
    with torch.inference_mode():
        for start in range(0, len(x), batch_size):
            batch = torch.from_numpy(x[start:start + batch_size])
            out.append(model(batch)[:, 0].numpy())
    return np.concatenate(out) if out else np.zeros((0, 64, 64), dtype=np.float32)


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


def _load_test(data_dir: str, mode: str) -> tuple[np.ndarray, np.ndarray]:
    entries = split_entries(data_dir, "test")
    if not entries:
        raise PerceptionError("expected at least one scene with split 'test'",
                              path=str(Path(data_dir) / "index.json"))
    pairs = [encode_scene(load_scene(data_dir, entry), mode)[:2] for entry in entries]
    return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])


def evaluate(*, data: str, weights: list[str], out: str, batch_size: int = 8) -> dict:
    """Scores every weights file on the test split and writes the reports; returns the JSON."""
    cache: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    models = []
    for path in weights:
        model, mode, meta = load_weights(path)
        if mode not in cache:
            cache[mode] = _load_test(data, mode)
        x, masks = cache[mode]
        prob = predict(model, x, batch_size=batch_size)
        models.append({"weights": str(path), "name": Path(path).name, "mode": mode,
                       "width": model.width, "meta": meta, "images": len(x),
                       **score_maps(prob, masks)})
    report = {"data": str(data), "split": "test", "thresholds": list(THRESHOLDS),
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


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.4f}"


def markdown_report(report: dict) -> str:
    """Tables 2 and 3 (ours beside the paper's) and the top-1 / top-1% table."""
    models = report["models"]
    n = models[0]["images"] if models else 0
    heads = [f"{MODE_TITLES[m['mode']]} ({m['name']})" for m in models]
    lines = [f"# Suction-region precision on the test split ({n} images)", "",
             "precision = #(pred >= t AND label = 1) / #(pred >= t) on each image's "
             "min-max-normalised 64x64 map, averaged over images (pooled over all pixels in "
             "brackets); the paper's eq. 4 is ambiguous, this is the standard precision.", ""]
    for key, title in (("raw", "Table 2: different inputs (no Gaussian)"),
                       ("gaussian", "Table 3: with the Gaussian filter (eq. 3)")):
        paper_heads = [f"paper {MODE_TITLES[m]}" for m in MODE_TITLES]
        lines += [f"## {title}", "", "| Threshold | " + " | ".join(heads + paper_heads) + " |",
                  "|---" * (1 + len(heads) + len(paper_heads)) + "|"]
        for t in THRESHOLDS:
            cells = []
            for m in models:
                tp = m[key]["threshold_precision"][f"{t:g}"]
                cells.append(f"{_fmt(tp['per_image'])} ({_fmt(tp['pooled'])})")
            cells += [f"{PAPER_TABLES[key][t][mode]:.4f}" for mode in MODE_TITLES]
            lines.append(f"| {t:g} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["## Top-1 and top-1% precision (as Zeng et al.)", "",
              "| model | top-1 | top-1 (Gaussian) | top-1% | top-1% (Gaussian) |",
              "|---|---|---|---|---|"]
    for head, m in zip(heads, models, strict=True):
        lines.append(f"| {head} | {m['raw']['top1']:.4f} | {m['gaussian']['top1']:.4f} | "
                     f"{m['raw']['top1pct']:.4f} | {m['gaussian']['top1pct']:.4f} |")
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
    parser.add_argument("--data", required=True, help="dataset directory (index.json)")
    parser.add_argument("--weights", required=True, nargs="+", help="weights files")
    parser.add_argument("--out", required=True, help="directory for the reports")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    evaluate(data=args.data, weights=args.weights, out=args.out, batch_size=args.batch_size)
    print((Path(args.out) / "metrics.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
