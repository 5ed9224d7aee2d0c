"""A depth-only baseline: flat, upward-facing, high surfaces score best.

Like the normal-variance baseline of Zeng et al.: from the point cloud of the
tote crop, each cell scores ``upward * flatness * height``, where ``upward``
keeps surfaces whose normal is within the seal angle of vertical, ``flatness``
falls with the variance of the normals over the cup's footprint, and
``height`` prefers the top of the pile. The score map then goes through the
same post-processing as the U-net's (eq. 3, plane-fit normals, NMS).
"""

import math

import cv2
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import Context, LeafSystem
from pydrake.systems.sensors import ImageDepth32F

from perception.encoding import OUTPUT_SIZE, as_matrix, backproject, compute_crop, valid_depth
from perception.postprocess import select_candidates
from perception.seal_check import SealCheck


def heuristic_map(depth: np.ndarray, *, K: np.ndarray, X_WC: RigidTransform | np.ndarray,
                  workspace_min_W: np.ndarray, workspace_max_W: np.ndarray,
                  cup_radius_m: float, max_angle_deg: float = 20.0):
    """The 64x64 score map of the tote crop (0..1) and its Crop."""
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim == 3:
        depth = depth[:, :, 0]
    X_WC = as_matrix(X_WC)
    h, w = depth.shape
    crop = compute_crop(K=K, X_WC=X_WC, workspace_min_W=workspace_min_W,
                        workspace_max_W=workspace_max_W, image_width=w, image_height=h)
    z = np.ascontiguousarray(crop.cut(depth))
    valid = valid_depth(z)
    p_W = backproject(z, K=K, u0=crop.u0, v0=crop.v0)  # NaN where there is no depth.
    p_W = p_W @ X_WC[:3, :3].T + X_WC[:3, 3]
    lo, hi = np.asarray(workspace_min_W, float), np.asarray(workspace_max_W, float)
    with np.errstate(invalid="ignore"):
        inside = valid & np.all((p_W >= lo) & (p_W <= hi), axis=-1)
    p_W = np.where(inside[..., None], p_W, 0.0)
    # Footprint of the cup in pixels at the median depth.
    z_typical = float(np.median(z[valid])) if valid.any() else 0.6
    radius_px = max(2, int(round(cup_radius_m * K[0, 0] / z_typical)))
    window = (2 * radius_px + 1,) * 2
    weight = cv2.blur(inside.astype(np.float32), window)

    def local_mean(values: np.ndarray) -> np.ndarray:
        blurred = cv2.blur(np.where(inside, values, 0.0).astype(np.float32), window)
        return blurred / np.maximum(weight, 1e-6)

    smooth = np.stack([local_mean(p_W[..., i]) for i in range(3)], axis=-1)
    # Normals of the smoothed surface over the footprint's span (noise averages out).
    k = radius_px
    du = np.zeros_like(smooth)
    dv = np.zeros_like(smooth)
    du[:, k:-k] = smooth[:, 2 * k:] - smooth[:, :-2 * k]
    dv[k:-k, :] = smooth[2 * k:, :] - smooth[:-2 * k, :]
    n = np.cross(dv, du)
    norm = np.maximum(np.linalg.norm(n, axis=-1), 1e-12)
    upward = np.abs(n[..., 2]) / norm
    # Flatness: the spread of the points about the footprint's mean height, less the
    # tilt the normal explains (curved or stepped surfaces spread more).
    spread = np.sqrt(np.maximum(local_mean(p_W[..., 2] ** 2) - smooth[..., 2] ** 2, 0.0))
    slope = np.sqrt(np.maximum(1 / np.maximum(upward, 1e-3) ** 2 - 1, 0))
    tilt_spread = radius_px * z_typical / K[0, 0] * slope
    roughness = np.maximum(spread - 0.5 * tilt_spread, 0.0)
    cos_max = math.cos(math.radians(max_angle_deg))
    height = np.clip((smooth[..., 2] - lo[2]) / max(hi[2] - lo[2], 1e-6), 0.0, 1.0)
    score = ((upward >= cos_max) * np.exp(-(roughness / 0.002) ** 2) * (0.2 + 0.8 * height)
             * (weight > 0.9) * inside)
    score_64 = cv2.resize(score.astype(np.float32), (OUTPUT_SIZE, OUTPUT_SIZE),
                          interpolation=cv2.INTER_AREA)
    return np.clip(score_64, 0.0, 1.0), crop


class HeuristicDetector(LeafSystem):
    """Suction candidates from depth alone (the flat-and-high baseline).

    .. pydrake_system::

        name: HeuristicDetector
        input_ports:
        - depth_image
        - X_WC
        output_ports:
        - candidates

    Computed only when ``candidates`` is evaluated (at capture).
    """

    def __init__(self, *, K: np.ndarray, workspace_min_W: np.ndarray,
                 workspace_max_W: np.ndarray, cup_radius_m: float, max_angle_deg: float = 20.0,
                 top_k: int = 5, nms_radius_m: float = 0.03, min_score: float = 0.05,
                 seal_check: SealCheck | None = None, max_tilt_deg: float | None = None):
        super().__init__()
        self._K = np.asarray(K, dtype=float)
        self._workspace = (np.asarray(workspace_min_W, float), np.asarray(workspace_max_W, float))
        self._cup_radius = float(cup_radius_m)
        self._max_angle = float(max_angle_deg)
        self._top_k, self._nms, self._min_score = int(top_k), float(nms_radius_m), min_score
        self._seal_check = seal_check
        self._max_tilt_deg = max_tilt_deg
        self._depth = self.DeclareAbstractInputPort(
            "depth_image", AbstractValue.Make(ImageDepth32F()))
        self._X_WC = self.DeclareAbstractInputPort("X_WC", AbstractValue.Make(RigidTransform()))
        self._candidates = self.DeclareAbstractOutputPort(
            "candidates", lambda: AbstractValue.Make([]), self._calc_candidates,
            prerequisites_of_calc={self.input_port_ticket(self._depth.get_index()),
                                   self.input_port_ticket(self._X_WC.get_index())})

    def depth_image_input_port(self):
        return self._depth

    def X_WC_input_port(self):
        return self._X_WC

    def candidates_output_port(self):
        return self._candidates

    @property
    def max_tilt_deg(self) -> float | None:
        """The steepest face offered, in degrees off the world's z (None: any)."""
        return self._max_tilt_deg

    def _calc_candidates(self, context: Context, output: AbstractValue) -> None:
        depth = np.array(self._depth.Eval(context).data[:, :, 0], dtype=np.float32)
        X_WC = self._X_WC.Eval(context)
        score, crop = heuristic_map(depth, K=self._K, X_WC=X_WC,
                                    workspace_min_W=self._workspace[0],
                                    workspace_max_W=self._workspace[1],
                                    cup_radius_m=self._cup_radius,
                                    max_angle_deg=self._max_angle)
        output.set_value(select_candidates(
            score, crop=crop, depth=depth, K=self._K, X_WC=X_WC,
            cup_radius_m=self._cup_radius, k=self._top_k, nms_radius_m=self._nms,
            workspace=self._workspace, min_score=self._min_score,
            seal_check=self._seal_check, max_tilt_deg=self._max_tilt_deg))
