"""The U-net suction point detector as a Drake LeafSystem."""

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import Context, LeafSystem, State, ValueProducer
from pydrake.systems.sensors import CameraInfo, ImageDepth32F, ImageRgba8U

from perception.background import DEFAULT_TOLERANCE_M, EmptyCapture
from perception.candidates import SuctionCandidate
from perception.encoding import OUTPUT_SIZE, Crop, points_encoding
from perception.inference import prepare_for_inference
from perception.postprocess import overlay_maps
from perception.seal_check import SealCheck
from perception.tiling import MAX_MM_PER_PIXEL, plan_tiles, tile_candidates, tile_maps
from perception.unet import load_weights


@dataclass
class DetectorResult:
    """One inference: the 64x64 probabilities, their crop and the candidates. A large
    workspace is seen in tiles (:mod:`perception.tiling`): ``maps`` holds each tile's map
    and crop, ``prob`` and ``crop`` the first tile's."""

    prob: np.ndarray = field(default_factory=lambda: np.zeros((OUTPUT_SIZE, OUTPUT_SIZE),
                                                              dtype=np.float32))
    crop: Crop | None = None
    candidates: list[SuctionCandidate] = field(default_factory=list)
    time_s: float = -np.inf  # the context time of the frame; -inf before the first one
    rgb: np.ndarray | None = None  # the colour frame (H, W, 3) the network saw
    maps: list[tuple[np.ndarray, Crop]] = field(default_factory=list)

    def tile_maps(self) -> list[tuple[np.ndarray, Crop]]:
        """Every tile's (map, crop): ``maps``, or the one ``prob`` and ``crop``."""
        return self.maps or ([(self.prob, self.crop)] if self.crop is not None else [])


class _CaptureLog(tuple):
    """An immutable tuple of DetectorResults; Drake copies state often, so copies share it."""

    def __deepcopy__(self, memo: dict) -> "_CaptureLog":
        return self


class SuctionPointDetector(LeafSystem):
    """Predicts suction points from an RGB-D frame with the Table 1 U-net.

    .. pydrake_system::

        name: SuctionPointDetector
        input_ports:
        - color_image
        - depth_image
        - X_WC
        output_ports:
        - candidates
        - probability_map

    ``color_image`` is an ImageRgba8U, ``depth_image`` an ImageDepth32F in
    metres (0, NaN or inf mean no depth, both registered to the same
    intrinsics), ``X_WC`` an abstract RigidTransform (the camera in the world,
    Drake's camera frame). ``candidates`` is an abstract
    list[SuctionCandidate] in the world frame, best first (possibly empty);
    ``probability_map`` is the colour image with the map overlaid (for
    replays).

    A workspace too large to see at the training scale in one 128x128 crop is seen in
    tiles (``max_mm_per_pixel``, :mod:`perception.tiling`); the tote of every shipped
    scenario is one crop. With ``empty_depth_m``, the depth of the empty tote from this
    camera (a real cell's one-off capture), candidates are offered only where most of the
    cup's footprint stands off it (:mod:`perception.background`). With ``max_tilt_deg``,
    a face whose normal leans further than that from the world's z is not offered (the
    station passes its planner's steepest approach). Candidates score at least
    ``min_score``; with a lower ``fallback_min_score``, a frame with none that high
    offers its best from ``fallback_min_score`` up instead (the last objects of a tote,
    on which the map is faint, rather than nothing).

    Inference is a cache entry that depends only on the three input ports, so
    it runs once per new frame when an output is evaluated, never on time or
    state changes; both outputs share it.

    With ``capture_log_period_s``, the detector keeps every frame it ran on
    (time, colour, map, crop, candidates) in its context's abstract state for
    run reports (:meth:`captures`): a periodic update looks at the inference
    cache without evaluating it, and logs a frame it has not logged yet.
    """

    def __init__(self, *, weights_path: str | Path, K: np.ndarray | None = None,
                 intrinsics: CameraInfo | None = None, workspace_min_W: np.ndarray,
                 workspace_max_W: np.ndarray, cup_radius_m: float, top_k: int = 5,
                 nms_radius_m: float = 0.03, device: str = "cpu", mode: str | None = None,
                 min_score: float = 0.0, capture_log_period_s: float | None = None,
                 precision: str = "auto", seal_check: SealCheck | None = None,
                 max_mm_per_pixel: float | None = MAX_MM_PER_PIXEL,
                 empty_depth_m: np.ndarray | None = None,
                 empty_tolerance_m: float = DEFAULT_TOLERANCE_M,
                 max_tilt_deg: float | None = None, fallback_min_score: float | None = None):
        super().__init__()
        if (K is None) == (intrinsics is None):
            raise ValueError("SuctionPointDetector needs exactly one of K or intrinsics")
        if intrinsics is not None:
            K = intrinsics.intrinsic_matrix()
            width, height = intrinsics.width(), intrinsics.height()
        else:
            K = np.asarray(K, dtype=float)
            if K.shape != (3, 3):
                raise ValueError(f"expected a 3x3 K, got shape {K.shape}")
            width = int(round(2 * (K[0, 2] + 0.5)))
            height = int(round(2 * (K[1, 2] + 0.5)))
        self._K = np.asarray(K, dtype=float)
        self._workspace = (np.asarray(workspace_min_W, dtype=float).reshape(3),
                           np.asarray(workspace_max_W, dtype=float).reshape(3))
        if not np.all(self._workspace[1] > self._workspace[0]):
            raise ValueError("expected workspace_min_W < workspace_max_W")
        if not cup_radius_m > 0 or top_k < 1 or not nms_radius_m >= 0:
            raise ValueError("expected cup_radius_m > 0, top_k >= 1 and nms_radius_m >= 0")
        self._cup_radius_m = float(cup_radius_m)
        self._top_k = int(top_k)
        self._nms_radius_m = float(nms_radius_m)
        self._min_score = float(min_score)
        if fallback_min_score is not None and not 0 <= fallback_min_score <= 1:
            raise ValueError(f"expected fallback_min_score in [0, 1] or None, got "
                             f"{fallback_min_score}")
        self._fallback_min_score = fallback_min_score
        self._seal_check = seal_check
        if max_tilt_deg is not None and not 0 <= max_tilt_deg <= 90:
            raise ValueError(f"expected max_tilt_deg in [0, 90] or None, got {max_tilt_deg}")
        self._max_tilt_deg = max_tilt_deg
        self._device = torch.device(device)
        self._model, self._mode, self._meta = load_weights(weights_path, mode=mode,
                                                           device=device)
        # The fast path (folded batch norm, channels-last, bf16 where the CPU has it); a
        # GPU device keeps the eager model.
        self._fast = (prepare_for_inference(self._model, precision)
                      if self._device.type == "cpu" else None)
        if max_mm_per_pixel is not None and not max_mm_per_pixel > 0:
            raise ValueError(f"expected max_mm_per_pixel > 0 or None, got {max_mm_per_pixel}")
        self._max_mm_per_pixel = max_mm_per_pixel
        # Checked and hole-filled once: every frame compares with the same empty tote.
        self._empty = (None if empty_depth_m is None
                       else EmptyCapture(empty_depth_m, tolerance_m=empty_tolerance_m))
        if self._empty is not None and self._empty.shape != (height, width):
            raise ValueError(f"expected the empty capture's depth to be {(height, width)}, "
                             f"got {self._empty.shape}")
        self._num_inferences = 0

        self._color = self.DeclareAbstractInputPort(
            "color_image", AbstractValue.Make(ImageRgba8U(width, height)))
        self._depth = self.DeclareAbstractInputPort(
            "depth_image", AbstractValue.Make(ImageDepth32F(width, height)))
        self._X_WC = self.DeclareAbstractInputPort("X_WC", AbstractValue.Make(RigidTransform()))
        inputs = {self.input_port_ticket(port.get_index())
                  for port in (self._color, self._depth, self._X_WC)}
        self._inference = self.DeclareCacheEntry(
            "inference", ValueProducer(allocate=lambda: AbstractValue.Make(DetectorResult()),
                                       calc=self._calc_inference),
            prerequisites_of_calc=inputs)
        on_inference = {self._inference.ticket()}
        self._candidates = self.DeclareAbstractOutputPort(
            "candidates", lambda: AbstractValue.Make([]), self._calc_candidates,
            prerequisites_of_calc=on_inference)
        self._probability_map = self.DeclareAbstractOutputPort(
            "probability_map", lambda: AbstractValue.Make(ImageRgba8U(width, height)),
            self._calc_probability_map, prerequisites_of_calc=on_inference)
        self._log_index = None
        if capture_log_period_s is not None:
            if not capture_log_period_s > 0:
                raise ValueError("expected capture_log_period_s > 0")
            self._log_index = self.DeclareAbstractState(AbstractValue.Make(_CaptureLog()))
            self.DeclarePeriodicUnrestrictedUpdateEvent(capture_log_period_s, 0.0,
                                                        self._log_capture)
            self.DeclareForcedUnrestrictedUpdateEvent(self._log_capture)  # For tests.

    # --- ports ---
    def color_image_input_port(self):
        return self._color

    def depth_image_input_port(self):
        return self._depth

    def X_WC_input_port(self):
        return self._X_WC

    def candidates_output_port(self):
        return self._candidates

    def probability_map_output_port(self):
        return self._probability_map

    @property
    def mode(self) -> str:
        """The input encoding of the loaded weights."""
        return self._mode

    @property
    def precision(self) -> str:
        """The inference precision in use: float32 or bfloat16."""
        return self._fast.precision if self._fast is not None else "float32"

    @property
    def max_tilt_deg(self) -> float | None:
        """The steepest face offered, in degrees off the world's z (None: any)."""
        return self._max_tilt_deg

    @property
    def num_inferences(self) -> int:
        """How many times the network has run (for tests and benchmarks)."""
        return self._num_inferences

    def captures(self, context: Context) -> list[DetectorResult]:
        """The logged frames, oldest first ([] without ``capture_log_period_s``)."""
        if self._log_index is None:
            return []
        return list(context.get_abstract_state(self._log_index).get_value())

    def eval_result(self, context: Context) -> DetectorResult:
        """The cached inference for this context's frame."""
        return self._inference.Eval(context)

    # --- calculations ---
    def _infer(self, x: torch.Tensor) -> torch.Tensor:
        """(N, C, 128, 128) inputs to (N, 1, 64, 64) probabilities on the CPU."""
        if self._fast is not None:
            return self._fast(x)
        with torch.inference_mode():
            return self._model(x.to(self._device)).cpu()

    def _calc_inference(self, context: Context, value: AbstractValue) -> None:
        rgb = self._color.Eval(context).data
        depth = self._depth.Eval(context).data[:, :, 0]
        X_WC = self._X_WC.Eval(context)
        if rgb.shape[:2] != depth.shape:
            raise ValueError(f"SuctionPointDetector: colour {rgb.shape[:2]} and depth "
                             f"{depth.shape} image sizes differ")
        X_WC = X_WC.GetAsMatrix4()
        tiles = plan_tiles(self._workspace, depth=depth, K=self._K, X_BC=X_WC,
                           image_width=rgb.shape[1], image_height=rgb.shape[0],
                           max_mm_per_pixel=self._max_mm_per_pixel)
        if not tiles:
            raise ValueError("SuctionPointDetector: the workspace box does not project into "
                             "the image")
        maps = tile_maps(self._infer, tiles, rgb=rgb, depth=depth, K=self._K, X_BC=X_WC,
                         mode=self._mode, points=points_encoding(self._meta))
        self._num_inferences += 1
        keep_C = None
        if self._empty is not None:
            keep_C = self._empty.compare(depth, K=self._K,
                                         cup_radius_m=self._cup_radius_m).offerable_C
        def candidates_from(min_score: float) -> list:
            return tile_candidates(
                maps, tiles, depth=depth, K=self._K, X_BC=X_WC, k=self._top_k,
                nms_radius_m=self._nms_radius_m, cup_radius_m=self._cup_radius_m,
                min_score=min_score, seal_check=self._seal_check, keep_C=keep_C,
                max_tilt_deg=self._max_tilt_deg)

        candidates = candidates_from(self._min_score)
        if not candidates and self._fallback_min_score is not None \
                and self._fallback_min_score < self._min_score:
            candidates = candidates_from(self._fallback_min_score)
        value.set_value(DetectorResult(prob=maps[0], crop=tiles[0].crop, candidates=candidates,
                                       time_s=context.get_time(),
                                       rgb=np.array(rgb[:, :, :3]),
                                       maps=[(m, t.crop) for m, t in zip(maps, tiles,
                                                                          strict=True)]))

    def _log_capture(self, context: Context, state: State) -> None:
        """Logs the last inference if it is new. It reads the cache entry's stored value
        (up to date or not) rather than evaluating it, so logging never runs the network."""
        if self._inference.is_out_of_date(context):
            last = self._inference.get_cache_entry_value(context).GetMutableValueOrThrow()
        else:
            last = self._inference.Eval(context)
        log = context.get_abstract_state(self._log_index).get_value()
        if last.rgb is None or (log and log[-1].time_s >= last.time_s):
            return
        state.get_mutable_abstract_state(self._log_index).set_value(_CaptureLog((*log, last)))

    def _calc_candidates(self, context: Context, output: AbstractValue) -> None:
        output.set_value(list(self._inference.Eval(context).candidates))

    def _calc_probability_map(self, context: Context, output: AbstractValue) -> None:
        result = self._inference.Eval(context)
        rgb = self._color.Eval(context).data
        image = output.get_mutable_value()
        h, w = rgb.shape[:2]
        if (image.height(), image.width()) != (h, w):
            image.resize(w, h)
        image.mutable_data[:] = overlay_maps(rgb, result.tile_maps(),
                                             candidates=result.candidates)
