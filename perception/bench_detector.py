"""Detector latency per frame, and the synthetic scenes it (and the tests) run on.

``python -m perception.bench_detector [--json OUT] [--threads 2]`` times
encode / infer / post-process (median over ``--frames`` 640x480 frames) for a
seeded random-init model at the paper's width (1.0) and at 0.5, on three
inference paths: eager float32 (the plain module), fast float32 and fast
bfloat16 (`perception.inference`: folded batch norm, channels-last, bf16
autocast), with each path's speed-up over eager float32 in the same run, and
prints a Markdown table.

The "LeafSystem Eval" column times `SuctionPointDetector` on the same model
and frames, frame by frame in turn with the other paths: FixValue of a new
frame, then Eval of ``candidates`` (the network runs once per frame, which
is checked, so there are no cache hits), comparable with "total". It used to
be timed in a separate pass, on another random model (unseeded) and another
scene, with the ``probability_map`` overlay drawing included (about 13-20 ms
a 640x480 frame here): the overlay made it larger than the total, and a
separate pass on a shared machine saw another load than the table's other
columns (probably the newcomer run's "far smaller" at the other width). The overlay is
now its own column.

The synthetic scenes are flat-topped discs (cylinders seen from above) on a
floor, in the dataset's format, so tests and benchmarks need no renderer;
`make_red_threshold_model` is a hand-set U-net with a known answer (it
marks red pixels), for tests of the pipeline around the network.
"""

import argparse
import inspect
import json
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.systems.sensors import ImageDepth32F, ImageRgba8U

from perception.detector import SuctionPointDetector
from perception.encoding import MODES, Crop, encode
from perception.inference import bf16_supported, prepare_for_inference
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


# (label, path, precision) of each inference path the benchmark compares.
PATHS: tuple[tuple[str, str, str], ...] = (
    ("eager float32", "eager", "float32"),
    ("fast float32", "fast", "float32"),
    ("fast bfloat16", "fast", "bfloat16"),
)


def _bench_model(mode: str, width: float, seed: int = 0) -> SuctionUNet:
    """The random-init model a width is timed with (seeded, so every path runs the same one)."""
    torch.manual_seed(seed)
    return SuctionUNet(MODES[mode], width).eval()


def _bench_scenes(frames: int) -> list[dict]:
    rng = np.random.default_rng(0)
    return [make_synthetic_scene(rng) for _ in range(min(frames, 4))]


def _eager(model: SuctionUNet) -> Callable[[torch.Tensor], torch.Tensor]:
    def run(x: torch.Tensor) -> torch.Tensor:
        with torch.inference_mode():
            return model(x)
    return run


class _SystemRunner:
    """A SuctionPointDetector on a model and frames, timed one new frame at a time."""

    def __init__(self, model: SuctionUNet, *, mode: str, scenes: list[dict],
                 precision: str = "float32"):
        kwargs = {"precision": precision} if _detector_has_precision() else {}
        if not kwargs and precision != "float32":
            raise ValueError("SuctionPointDetector has no precision argument yet")
        self.precision = precision
        self.via = "fast" if kwargs else "eager"
        self.scenes = scenes
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "w.pt"
            save_weights(model, path, mode=mode)
            self.detector = SuctionPointDetector(
                weights_path=path, K=scenes[0]["K"], workspace_min_W=WORKSPACE_MIN_W,
                workspace_max_W=WORKSPACE_MAX_W, cup_radius_m=0.01, **kwargs)
        self.context = self.detector.CreateDefaultContext()
        h, w = scenes[0]["depth"].shape
        self.frames = []
        for scene in scenes:
            color, depth = ImageRgba8U(w, h), ImageDepth32F(w, h)
            color.mutable_data[:, :, :3] = scene["rgb"]
            color.mutable_data[:, :, 3] = 255
            depth.mutable_data[:, :, 0] = scene["depth"]
            self.frames.append((color, depth, RigidTransform(scene["X_WC"])))

    def step(self, k: int) -> tuple[float, float]:
        """(Eval of candidates, Eval of probability_map) seconds for frame k, made new."""
        color, depth, X_WC = self.frames[k % len(self.frames)]
        detector, context = self.detector, self.context
        before = detector.num_inferences
        t0 = time.perf_counter()
        detector.color_image_input_port().FixValue(context, color)
        detector.depth_image_input_port().FixValue(context, depth)
        detector.X_WC_input_port().FixValue(context, X_WC)
        detector.candidates_output_port().Eval(context)
        t1 = time.perf_counter()
        detector.probability_map_output_port().Eval(context)
        t2 = time.perf_counter()
        if detector.num_inferences != before + 1:
            raise RuntimeError(f"a new frame ran the network {detector.num_inferences - before}"
                               " times, expected once")
        return t1 - t0, t2 - t1


def _detector_has_precision() -> bool:
    return "precision" in inspect.signature(SuctionPointDetector).parameters


def detector_precisions() -> list[str]:
    """The precisions SuctionPointDetector can be built with (float32 alone until it takes
    a ``precision`` argument)."""
    if not _detector_has_precision():
        return ["float32"]
    return ["float32", "bfloat16"] if bf16_supported() else ["float32"]


def bench(*, mode: str, width: float, frames: int, cup_radius_m: float = 0.01,
          paths: tuple[tuple[str, str, str], ...] = PATHS, warmup: int = 3,
          system: bool = True) -> tuple[list[dict], list[dict]]:
    """Median ms per frame of each inference path, and of the LeafSystem: (paths, systems).

    Every path runs the same seeded random-init model on the same frames, and
    the paths (and the LeafSystem) take turns frame by frame, so a change in
    machine load hits them alike. Per path: ``encode_ms``, ``infer_ms``,
    ``postprocess_ms``, ``total_ms`` (median of per-frame sums),
    ``speedup_infer`` / ``speedup_total`` (eager float32's median over the
    path's, same run), ``prepare_ms`` (fold and cast) and ``first_frame_ms``
    (the first inference, the warm-up a fresh process pays once). Per
    LeafSystem precision: ``eval_ms`` (FixValue of a new frame + Eval of
    ``candidates``: one network run, checked, so comparable with
    ``total_ms``) and ``overlay_ms`` (Eval of ``probability_map`` after it:
    the inference is cached, so the drawing alone).
    """
    model = _bench_model(mode, width)
    scenes = _bench_scenes(frames)
    runners: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {}
    rows: dict[str, dict] = {}
    x0 = torch.from_numpy(_encode(scenes[0], mode)[0])[None]
    for label, path, precision in paths:
        if path == "fast" and precision == "bfloat16" and not bf16_supported():
            continue
        t0 = time.perf_counter()
        runner = _eager(model) if path == "eager" else prepare_for_inference(
            model, precision=precision)
        t1 = time.perf_counter()
        runner(x0)
        t2 = time.perf_counter()
        runners[label] = runner
        rows[label] = {"mode": mode, "width": width, "path": path, "precision": precision,
                       "label": label, "prepare_ms": 1000 * (t1 - t0),
                       "first_frame_ms": 1000 * (t2 - t1)}
    systems = [_SystemRunner(model, mode=mode, scenes=scenes, precision=precision)
               for precision in (detector_precisions() if system else [])]
    times = {label: {"encode": [], "infer": [], "postprocess": []} for label in runners}
    system_times: list[tuple[list[float], list[float]]] = [([], []) for _ in systems]
    for i in range(-warmup, frames):
        scene = scenes[i % len(scenes)]
        for label, runner in runners.items():
            t0 = time.perf_counter()
            x, crop = _encode(scene, mode)
            t1 = time.perf_counter()
            prob = runner(torch.from_numpy(x)[None])[0, 0].numpy()
            t2 = time.perf_counter()
            select_candidates(prob, crop=crop, depth=scene["depth"], K=scene["K"],
                              X_WC=scene["X_WC"], cup_radius_m=cup_radius_m,
                              workspace=(WORKSPACE_MIN_W, WORKSPACE_MAX_W))
            t3 = time.perf_counter()
            if i >= 0:
                times[label]["encode"].append(t1 - t0)
                times[label]["infer"].append(t2 - t1)
                times[label]["postprocess"].append(t3 - t2)
        for runner, (evals, overlays) in zip(systems, system_times, strict=True):
            eval_s, overlay_s = runner.step(i)
            if i >= 0:
                evals.append(eval_s)
                overlays.append(overlay_s)
    for label, samples in times.items():
        totals = [a + b + c for a, b, c in zip(*samples.values(), strict=True)]
        rows[label].update({f"{k}_ms": _median_ms(v) for k, v in samples.items()})
        rows[label]["total_ms"] = _median_ms(totals)
    base = rows.get("eager float32")
    for row in rows.values():
        for key in ("infer", "total"):
            row[f"speedup_{key}"] = (base[f"{key}_ms"] / row[f"{key}_ms"]) if base else None
    system_rows = [{"mode": mode, "width": width, "precision": runner.precision,
                    "via": runner.via, "eval_ms": _median_ms(evals),
                    "overlay_ms": _median_ms(overlays)}
                   for runner, (evals, overlays) in zip(systems, system_times, strict=True)]
    return list(rows.values()), system_rows


def _encode(scene: dict, mode: str) -> tuple[np.ndarray, Crop]:
    return encode(scene["rgb"], scene["depth"], mode=mode, K=scene["K"], X_WC=scene["X_WC"],
                  workspace_min_W=WORKSPACE_MIN_W, workspace_max_W=WORKSPACE_MAX_W)


def _fmt(value: float | None, digits: int = 1, suffix: str = "") -> str:
    return "-" if value is None else f"{value:.{digits}f}{suffix}"


def markdown_table(results: list[dict], systems: list[dict]) -> str:
    """The latency table: one row per mode, width and inference path."""
    lines = ["| mode | width | path | encode ms | infer ms | post-process ms | total ms | "
             "infer speed-up | total speed-up | first frame ms | "
             "LeafSystem Eval ms (new frame, candidates) | "
             "LeafSystem overlay ms (cached) |", "|---" * 12 + "|"]
    for r in results:
        system = next((s for s in systems if (s["mode"], s["width"], s["precision"], s["via"])
                       == (r["mode"], r["width"], r["precision"], r["path"])), None)
        lines.append(
            f"| {r['mode']} | {r['width']:g} | {r['label']} | {r['encode_ms']:.1f} | "
            f"{r['infer_ms']:.1f} | {r['postprocess_ms']:.1f} | {r['total_ms']:.1f} | "
            f"{_fmt(r['speedup_infer'], 2, 'x')} | {_fmt(r['speedup_total'], 2, 'x')} | "
            f"{r['first_frame_ms']:.0f} | {_fmt(system and system['eval_ms'])} | "
            f"{_fmt(system and system['overlay_ms'])} |")
    return "\n".join(lines)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m perception.bench_detector", description=__doc__.splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--frames", type=int, default=20, help="timed frames (median)")
    parser.add_argument("--modes", nargs="+", default=["rgbpoints"], choices=sorted(MODES),
                        help="input encodings")
    parser.add_argument("--widths", type=float, nargs="+", default=[1.0, 0.5],
                        help="U-net widths (1.0 is the paper's Table 1)")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--json", metavar="OUT", default=None,
                        help="also write the figures as JSON to this file")
    parser.add_argument("--no-system", action="store_true",
                        help="skip the LeafSystem columns")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Prints the latency table (and writes --json)."""
    args = _parser().parse_args(argv)
    if args.frames < 1 or args.threads < 1:
        raise SystemExit("error: expected --frames >= 1 and --threads >= 1")
    torch.set_num_threads(args.threads)
    results: list[dict] = []
    systems: list[dict] = []
    for mode in args.modes:
        for width in args.widths:
            rows, system_rows = bench(mode=mode, width=width, frames=args.frames,
                                      system=not args.no_system)
            results += rows
            systems += system_rows
    header = (f"640x480 frames, median of {args.frames}, torch {torch.__version__}, "
              f"{torch.get_num_threads()} threads, bf16 supported: {bf16_supported()}")
    print(header + "\n")
    print(markdown_table(results, systems))
    print(f"\n{TABLE_NOTE}")
    if args.json:
        payload = {"torch": str(torch.__version__), "threads": torch.get_num_threads(),
                   "frames": args.frames, "bf16_supported": bf16_supported(),
                   "results": results, "leafsystem": systems, "note": TABLE_NOTE}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(payload, indent=1))
    return 0


TABLE_NOTE = (
    "Speed-ups are over eager float32 in the same run. First frame: the first inference "
    "after preparing the path (warm-up). LeafSystem Eval: SuctionPointDetector on the same "
    "model and frames, FixValue of a new frame + Eval of `candidates` (one network run per "
    "frame, checked; encode + infer + post-process + input copies), on the path the detector "
    "is built with; overlay: the Eval of `probability_map` after it (inference cached, "
    "drawing only).")


if __name__ == "__main__":
    raise SystemExit(main())
