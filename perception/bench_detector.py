"""Detector latency per frame, and the synthetic scenes it (and the tests) run on.

``python -m perception.bench_detector`` times encode / infer / post-process
(median over ``--frames`` 640x480 frames) for random-init models at the
paper's width (1.0) and at 0.5, and prints a Markdown table.

The synthetic scenes are flat-topped discs (cylinders seen from above) on a
floor, in the dataset's format, so tests and benchmarks need no renderer;
`make_red_threshold_model` is a hand-set U-net with a known answer (it
marks red pixels), for tests of the pipeline around the network.
"""

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.systems.sensors import ImageDepth32F, ImageRgba8U

from perception.detector import SuctionPointDetector
from perception.encoding import MODES, encode
from perception.postprocess import select_candidates
from perception.unet import SuctionUNet, save_weights, scaled_channels

WORKSPACE_MIN_W = np.array([-0.15, -0.12, 0.0])
WORKSPACE_MAX_W = np.array([0.15, 0.12, 0.12])
CAMERA_HEIGHT_M = 0.7
FLOOR_RGB = (90, 90, 95)


def synthetic_camera(*, width: int = 640, height: int = 480, focal: float = 500.0,
                     tilt_rad: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(K, X_WC) for a camera 0.7 m above the floor looking down, tilted about world x."""
    K = np.array([[focal, 0.0, width / 2 - 0.5], [0.0, focal, height / 2 - 0.5],
                  [0.0, 0.0, 1.0]])
    X_WC = RigidTransform(RollPitchYaw(np.pi + tilt_rad, 0.0, 0.0),
                          [0.0, -CAMERA_HEIGHT_M * np.tan(tilt_rad), CAMERA_HEIGHT_M])
    return K, X_WC.GetAsMatrix4()


def render_discs(discs: list[tuple[float, float, float, float]], *, K: np.ndarray,
                 X_WC: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Ray-casts disc tops (x, y, top z, radius) over the floor z = 0.

    Returns (depth (H, W) float32 metres, label (H, W) int32, -1 for the floor).
    """
    u, v = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
    rays_C = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(K).T  # z_C = 1
    d_W = rays_C @ X_WC[:3, :3].T
    o_W = X_WC[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(d_W[..., 2] < 0, -o_W[2] / d_W[..., 2], np.inf)
        label = np.full((height, width), -1, dtype=np.int32)
        for i, (x, y, z_top, radius) in enumerate(discs):
            t = (z_top - o_W[2]) / d_W[..., 2]
            hit = o_W + t[..., None] * d_W
            on_top = (t > 0) & ((hit[..., 0] - x) ** 2 + (hit[..., 1] - y) ** 2 <= radius**2)
            closer = on_top & (t < depth)
            depth[closer] = t[closer]
            label[closer] = i
    depth = np.where(np.isfinite(depth), depth, 0.0)
    return depth.astype(np.float32), label


def make_synthetic_scene(rng: np.random.Generator, *, width: int = 640, height: int = 480,
                         n_discs: int = 3, hole_fraction: float = 0.01,
                         cup_radius_m: float = 0.01, tilt_rad: float = 0.0) -> dict:
    """One scene in the dataset's .npz format: reddish discs on a grey floor.

    ``mask`` is 1 on disc tops farther than ``cup_radius_m`` from the rim.
    Also returns ``discs`` (N, 4): x, y, top z, radius.
    """
    K, X_WC = synthetic_camera(width=width, height=height, tilt_rad=tilt_rad)
    discs: list[tuple[float, float, float, float]] = []
    while len(discs) < n_discs:
        radius = rng.uniform(0.028, 0.04)
        x = rng.uniform(WORKSPACE_MIN_W[0] + radius, WORKSPACE_MAX_W[0] - radius)
        y = rng.uniform(WORKSPACE_MIN_W[1] + radius, WORKSPACE_MAX_W[1] - radius)
        if all(np.hypot(x - a, y - b) > radius + r + 0.01 for a, b, _, r in discs):
            discs.append((x, y, rng.uniform(0.02, 0.08), radius))
    depth, label = render_discs(discs, K=K, X_WC=X_WC, width=width, height=height)
    rgb = np.empty((height, width, 3), dtype=np.float64)
    rgb[:] = FLOOR_RGB
    mask = np.zeros((height, width), dtype=np.uint8)
    u, v = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
    p_C = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(K).T * depth[..., None]
    p_W = p_C @ X_WC[:3, :3].T + X_WC[:3, 3]
    for i, (x, y, _, radius) in enumerate(discs):
        on = label == i
        rgb[on] = (rng.uniform(190, 250), rng.uniform(30, 90), rng.uniform(30, 90))
        inner = np.hypot(p_W[..., 0] - x, p_W[..., 1] - y) <= radius - cup_radius_m
        mask[on & inner] = 1
    rgb = np.clip(rgb + rng.normal(0, 4, rgb.shape), 0, 255).astype(np.uint8)
    holes = rng.random(depth.shape) < hole_fraction
    depth[holes] = 0.0
    return {"rgb": rgb, "depth": depth, "label": label, "mask": mask, "K": K, "X_WC": X_WC,
            "workspace_min_W": WORKSPACE_MIN_W.copy(), "workspace_max_W": WORKSPACE_MAX_W.copy(),
            "seed": np.int64(0), "discs": np.array(discs)}


def write_synthetic_dataset(out_dir: str | Path, *, n_scenes: int = 6, seed: int = 0,
                            width: int = 640, height: int = 480,
                            splits: list[str] | None = None) -> Path:
    """Writes a dataset (index.json + .npz scenes); default splits cycle 4 train, 1 val, 1 test."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cycle = ["train"] * 4 + ["val", "test"]
    splits = splits or [cycle[i % len(cycle)] for i in range(n_scenes)]
    scenes = []
    for i in range(n_scenes):
        rng = np.random.default_rng([seed, i])
        scene = make_synthetic_scene(rng, width=width, height=height,
                                     n_discs=int(rng.integers(2, 5)))
        scene["seed"] = np.int64(seed * 100000 + i)
        name = f"scene_{i:05d}"
        np.savez_compressed(out_dir / f"{name}.npz", **scene)
        scenes.append({"id": name, "file": f"{name}.npz", "split": splits[i]})
    (out_dir / "index.json").write_text(json.dumps({"version": 1, "scenes": scenes}, indent=1))
    return out_dir


def make_red_threshold_model(in_channels: int, width: float = 0.25, *, threshold: float = 0.55,
                             gain: float = 20.0) -> SuctionUNet:
    """A hand-set U-net whose logits are gain * (R - threshold), R the input's channel 0.

    The red channel goes through conv1-3 (centre taps), the 64x64 skip and
    conv7-9; every other weight is zero. BatchNorm keeps its initial running
    statistics, so in eval mode it is (almost) the identity.
    """
    model = SuctionUNet(in_channels, width)
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, (torch.nn.Conv2d, torch.nn.ConvTranspose2d)):
                module.weight.zero_()
                if module.bias is not None:
                    module.bias.zero_()
        model.conv1[0].weight[0, 0, 5, 5] = 1.0
        model.conv2[0].weight[0, 0, 3, 3] = 1.0
        model.conv3[0].weight[0, 0, 2, 2] = 1.0
        model.conv7[0].weight[0, scaled_channels(224, width), 1, 1] = 1.0  # conv3's skip
        model.conv8[0].weight[0, 0, 1, 1] = 1.0
        model.conv9.weight[0, 0, 2, 2] = gain
        model.conv9.bias[0] = -gain * threshold
    return model.eval()


def _median_ms(samples: list[float]) -> float:
    return 1000.0 * statistics.median(samples)


def bench(*, mode: str, width: float, frames: int, cup_radius_m: float = 0.01) -> dict:
    """Median encode / infer / post-process / total seconds per frame for one model."""
    model = SuctionUNet(MODES[mode], width).eval()
    rng = np.random.default_rng(0)
    scenes = [make_synthetic_scene(rng) for _ in range(min(frames, 4))]
    times: dict[str, list[float]] = {"encode": [], "infer": [], "postprocess": []}
    with torch.inference_mode():
        for i in range(-3, frames):  # three warm-up frames
            scene = scenes[i % len(scenes)]
            t0 = time.perf_counter()
            x, crop = encode(scene["rgb"], scene["depth"], mode=mode, K=scene["K"],
                             X_WC=scene["X_WC"], workspace_min_W=WORKSPACE_MIN_W,
                             workspace_max_W=WORKSPACE_MAX_W)
            t1 = time.perf_counter()
            prob = model(torch.from_numpy(x)[None])[0, 0].numpy()
            t2 = time.perf_counter()
            select_candidates(prob, crop=crop, depth=scene["depth"], K=scene["K"],
                              X_WC=scene["X_WC"], cup_radius_m=cup_radius_m,
                              workspace=(WORKSPACE_MIN_W, WORKSPACE_MAX_W))
            t3 = time.perf_counter()
            if i < 0:
                continue
            times["encode"].append(t1 - t0)
            times["infer"].append(t2 - t1)
            times["postprocess"].append(t3 - t2)
    totals = [a + b + c for a, b, c in zip(*times.values(), strict=True)]
    return {**{k: _median_ms(v) for k, v in times.items()}, "total": _median_ms(totals)}


def bench_system(*, mode: str, width: float, frames: int) -> float:
    """Median ms per new frame through the LeafSystem (FixValue + Eval of both outputs)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "w.pt"
        save_weights(SuctionUNet(MODES[mode], width), path, mode=mode)
        scene = make_synthetic_scene(np.random.default_rng(1))
        detector = SuctionPointDetector(weights_path=path, K=scene["K"],
                                        workspace_min_W=WORKSPACE_MIN_W,
                                        workspace_max_W=WORKSPACE_MAX_W, cup_radius_m=0.01)
    context = detector.CreateDefaultContext()
    h, w = scene["depth"].shape
    color, depth = ImageRgba8U(w, h), ImageDepth32F(w, h)
    color.mutable_data[:, :, :3] = scene["rgb"]
    color.mutable_data[:, :, 3] = 255
    detector.X_WC_input_port().FixValue(context, RigidTransform(scene["X_WC"]))
    samples = []
    for i in range(-3, frames):  # three warm-up frames; each frame differs, so it is recomputed
        depth.mutable_data[:, :, 0] = scene["depth"] + 1e-4 * (i % 2)
        t0 = time.perf_counter()
        detector.color_image_input_port().FixValue(context, color)
        detector.depth_image_input_port().FixValue(context, depth)
        detector.candidates_output_port().Eval(context)
        detector.probability_map_output_port().Eval(context)
        if i >= 0:
            samples.append(time.perf_counter() - t0)
    return _median_ms(samples)


def main(argv: list[str] | None = None) -> None:
    """Prints the latency table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--modes", nargs="+", default=["rgbpoints"], choices=sorted(MODES))
    parser.add_argument("--widths", type=float, nargs="+", default=[1.0, 0.5])
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"640x480 frames, median of {args.frames}, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads\n")
    print("| mode | width | encode ms | infer ms | post-process ms | total ms | "
          "LeafSystem Eval ms |")
    print("|---|---|---|---|---|---|---|")
    for mode in args.modes:
        for width in args.widths:
            r = bench(mode=mode, width=width, frames=args.frames)
            system = bench_system(mode=mode, width=width, frames=args.frames)
            print(f"| {mode} | {width:g} | {r['encode']:.1f} | {r['infer']:.1f} | "
                  f"{r['postprocess']:.1f} | {r['total']:.1f} | {system:.1f} |")


if __name__ == "__main__":
    main()
