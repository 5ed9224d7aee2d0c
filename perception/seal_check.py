"""Will the cup seal here? A geometric check of a candidate against the depth image.

The network (or heuristic) says where suction looks good; this asks the
point cloud whether the cup's lip would find a surface. Points are sampled on
the cup's footprint, a disc of the cup's radius on the candidate's tangent
plane (through p_C, normal n_C): the lip circle and an inner ring. Each sample
is projected into the depth image and compared with what the camera measured
along that ray, as a signed distance along the normal:

- within ``tolerance_m``: a surface where the lip needs one;
- below the plane (farther from the camera): a gap or an edge, where the lip
  leaks (a thin side, the rim of a narrow cylinder, a crack between objects);
- above the plane: something stands in the cup's way.

A candidate passes when enough of its footprint has depth and enough of that
lies on the plane, and when the surface under it is not curved more tightly
than the cup can follow: a quadric fitted to the points within
``curvature_patch`` cup radii gives the principal curvatures, and the smaller
principal radius must be at least ``min_radius_m`` (a lying cylinder narrower
than that, a small sphere, a handle). With ``max_lip_gap_m``, the two principal
curvatures also give the gap the gripper's own rim test would find under its lip
(the lip points' and the centre's deviation from their plane): a ball sags under
the lip in every direction, so it leaks at a radius where a cylinder of the same
radius still seals. The fit averages over hundreds of points, so it holds under
depth noise where the lip samples alone would not. Yet it still scatters (about
0.5% of the radius at 0.57 m, three times that at 0.85 m, more on real depth),
and the detector tries many footprints a frame: on an object just under the
limit, one now and then passes by chance, and that one is offered. So with
``bound_sigmas`` the fitted curvatures are also taken that many of their
standard errors tighter, and must still pass the gripper's own limits
(``bound_min_radius_m``, ``bound_max_lip_gap_m``): a near view's fit is sure
and the limits decide, a far or noisy one's is not and the bound does. It works
in the camera frame only, so any camera and any object can use it.
"""

from dataclasses import dataclass

import numpy as np

from perception.encoding import points_near, window_median_depth

_RIM_SAMPLES = 16
_INNER_SAMPLES = 8
_INNER_RADIUS = 0.5  # of the cup radius
_MIN_FIT_POINTS = 12
# The quadric is refitted to the points within this many robust sigmas of the last fit
# (never closer than the floor), so a neighbour's surface at the disc's edge, or a depth
# artefact, does not flatten it; each round also corrects the target for the last fit's
# circle sag. The rounds stop once the curvature moves by under _CONVERGED of itself:
# over 2 cup radii a ball of 15 mm needs about 8 (after 5 it still read 17.3 mm).
_FIT_ROUNDS = 12
_CONVERGED = 1e-3
_INLIER_SIGMAS = 2.5
_INLIER_FLOOR_M = 0.0005
# The fitted curvature radius must be at least this multiple of the gripper's limit. The
# fit over 2 cup radii scatters by under 1% at household's 0.57 m under the station
# camera's noise (about 1.5% at 0.85 m), and the bound below guards that scatter, so the
# check holds the gripper's own limit: in 60 frames no lying cylinder of 18-19.5 mm
# passes at 0.57 or 0.85 m, a 20.5 mm one passes in 93% at 0.57 m (python -m
# perception.seal_scatter --shape cylinder). The looser fit over 1.5 cup radii before
# (about 4%) took 1.05; at 1.05 the sharper fit left the cylinders scenario four lying
# cylinders of 20.0-20.5 mm that the cup seals (README "The seal check").
CURVATURE_MARGIN = 1.0
# The predicted lip gap must be at most the gripper's rim gap over this. A ball sags under
# the lip in every direction, so this is the test that skips balls the cup cannot seal
# (the curvature limit skips thin cylinders lying down): each test has its own margin. At
# 1.05 household's 23.2 mm balls (unsealable) were tried again; at 1.1 they are not.
LIP_GAP_MARGIN = 1.1
# The curvature is fitted over this many cup radii: past the lip a curved surface falls
# further from the plane, so the fit scatters less than over the lip's disc alone. On a
# lying 20 mm cylinder 2 cup radii reach its silhouette, and the fitted curvature
# scattered by about 0.5% at 0.57 m and 1.5% at 0.85 m, against 3% and 6% over 1.5
# cup radii before the two-pass fit (python -m perception.seal_scatter --shape
# cylinder). The circle correction keeps it exact on a cylinder or a ball of any
# radius; a neighbour past a thin cylinder's silhouette (under 16 mm, which the plane
# test skips anyway) can flatten it.
CURVATURE_PATCH = 2.0
# The curvature is fitted to about this many depth points of the patch: every pixel of a
# 2 cup-radius patch from 0.38 m away, for the scenarios' 640x480 camera at 45 degrees.
# With 900 (every second row and column at the household camera's 0.57 m) the fit
# scattered enough under the camera's noise that balls the cup cannot seal passed the
# lip-gap test in some frames (python -m perception.seal_scatter --curvature-points 900).
CURVATURE_POINTS = 3000
# The station's default gripper, station.suction.SuctionConfig's: a 20 mm cup, a 2 mm rim
# gap, a curvature limit of 2 cup radii and 8 lip points (perception does not import
# station; tests/test_seal_check.py checks that they agree).
CUP_DIAMETER_M, MAX_RIM_GAP_M, CURVATURE_FACTOR, LIP_SAMPLES = 0.02, 0.002, 2.0, 8
# The fitted curvatures, this many of their standard errors tighter, must pass the
# gripper's own limits (no margin). The standard error, to first order in independent
# depth noise, is about 1.3 times the fit's scatter over noisy frames (python -m
# perception.seal_scatter prints both). At 0.85 m the limit alone passes a lying
# 19.5 mm cylinder in 8% of frames, the bound in none; at 0.57 m it skips the 20.0 mm
# ones at the limit, and keeps 20.5 mm ones as often.
BOUND_SIGMAS = 2.0


@dataclass(frozen=True)
class SealCheck:
    """Settings of the footprint check.

    Attributes:
        tolerance_m: the largest distance (m) of a footprint sample from the
            tangent plane that still counts as on it (the lip's compliance plus
            the depth noise). Valid: > 0.
        min_on_plane: the fraction of the footprint samples with depth that must
            be on the plane. Valid: 0 < value <= 1.
        min_known: the fraction of the footprint samples that must have depth
            (a footprint mostly without depth cannot be judged). Valid: 0..1.
        min_radius_m: the smallest principal radius of curvature (m) the cup can
            seal on (the gripper's min_radius_of_curvature_factor x cup radius);
            0 turns the curvature test off. Valid: >= 0.
        curvature_patch: the radius of the disc the curvature is fitted over, in cup
            radii. Past the lip the surface bends further from the plane, so a wider
            disc measures the curvature with less scatter. Valid: >= 1.
        max_lip_gap_m: the largest gap (m) the lip can close, as the gripper's rim
            test measures it (its suction.max_rim_gap over its rim_samples lip
            points and the centre), predicted from the fitted curvatures; 0 turns
            the test off. Valid: >= 0.
        lip_samples: the gripper's lip points (its suction.rim_samples). Valid: >= 3.
        curvature_points: about how many depth points of the patch the curvature is
            fitted to (the patch's pixels on a stride that keeps about this many); more
            points, less scatter under depth noise. Valid: >= 12.
        bound_sigmas: how many standard errors of the fit the curvatures are taken
            tighter for the bound tests; 0 turns them off. Valid: >= 0.
        bound_min_radius_m: the smallest principal radius of curvature (m) the fit's
            bound may have (the gripper's limit, without min_radius_m's margin); 0: no
            such test. Valid: >= 0.
        bound_max_lip_gap_m: the largest lip gap (m) the fit's bound may leave (the
            gripper's rim gap, without max_lip_gap_m's margin); 0: no such test.
            Valid: >= 0.
    """

    tolerance_m: float = 0.003
    min_on_plane: float = 0.9
    min_known: float = 0.5
    min_radius_m: float = 0.02
    curvature_patch: float = CURVATURE_PATCH
    max_lip_gap_m: float = 0.0
    lip_samples: int = 8
    curvature_points: int = CURVATURE_POINTS
    bound_sigmas: float = 0.0
    bound_min_radius_m: float = 0.0
    bound_max_lip_gap_m: float = 0.0

    def __post_init__(self) -> None:
        if not self.tolerance_m > 0 or not 0 < self.min_on_plane <= 1 \
                or not 0 <= self.min_known <= 1 or not self.min_radius_m >= 0 \
                or not self.curvature_patch >= 1 or not self.max_lip_gap_m >= 0 \
                or not self.lip_samples >= 3 or not self.curvature_points >= _MIN_FIT_POINTS \
                or not self.bound_sigmas >= 0 or not self.bound_min_radius_m >= 0 \
                or not self.bound_max_lip_gap_m >= 0:
            raise ValueError("SealCheck expects tolerance_m > 0, 0 < min_on_plane <= 1, "
                             "0 <= min_known <= 1, min_radius_m >= 0, curvature_patch "
                             ">= 1, max_lip_gap_m >= 0, lip_samples >= 3, "
                             f"curvature_points >= {_MIN_FIT_POINTS} and bound_sigmas, "
                             f"bound_min_radius_m, bound_max_lip_gap_m >= 0, got {self}")

    @property
    def fits_curvature(self) -> bool:
        """Whether any test needs the fitted curvatures."""
        return self.min_radius_m > 0 or self.max_lip_gap_m > 0 or (
            self.bound_sigmas > 0 and (self.bound_min_radius_m > 0
                                       or self.bound_max_lip_gap_m > 0))


def gripper_seal_check(curvature_margin: float = CURVATURE_MARGIN,
                       lip_gap_margin: float = LIP_GAP_MARGIN, *,
                       cup_radius_m: float = CUP_DIAMETER_M / 2,
                       max_rim_gap_m: float = MAX_RIM_GAP_M,
                       curvature_factor: float = CURVATURE_FACTOR,
                       lip_samples: int = LIP_SAMPLES, bound_sigmas: float = BOUND_SIGMAS,
                       **settings) -> SealCheck:
    """The check a detector runs for a gripper (the station's default one unless told):
    its curvature limit (``curvature_factor`` cup radii) times ``curvature_margin``, and
    its rim test's gap (``max_rim_gap_m`` over ``lip_samples`` lip points) over
    ``lip_gap_margin``; a margin of 0 turns its test off. The fit's curvatures
    ``bound_sigmas`` standard errors tighter must pass the same two limits without
    their margins (0: no bound tests). ``settings``: SealCheck's other fields."""
    limit_m = curvature_factor * cup_radius_m
    return SealCheck(min_radius_m=curvature_margin * limit_m,
                     max_lip_gap_m=max_rim_gap_m / lip_gap_margin if lip_gap_margin > 0
                     else 0.0, lip_samples=int(lip_samples), bound_sigmas=bound_sigmas,
                     bound_min_radius_m=limit_m if curvature_margin > 0 else 0.0,
                     bound_max_lip_gap_m=max_rim_gap_m if lip_gap_margin > 0 else 0.0,
                     **settings)


def footprint_samples(p_C: np.ndarray, n_C: np.ndarray, radius_m: float) -> np.ndarray:
    """(N, 3) points of the cup's footprint in the camera frame: the lip circle and an
    inner ring on the plane through p_C with normal n_C."""
    a, b, _ = _tangent_frame(n_C)
    rings = []
    for count, scale in ((_RIM_SAMPLES, 1.0), (_INNER_SAMPLES, _INNER_RADIUS)):
        angle = np.arange(count) * 2 * np.pi / count
        rings.append(scale * radius_m * (np.cos(angle)[:, None] * a + np.sin(angle)[:, None] * b))
    return np.asarray(p_C, dtype=float) + np.concatenate(rings)


def footprint_distances(depth: np.ndarray, *, K: np.ndarray, p_C: np.ndarray,
                        n_C: np.ndarray, radius_m: float) -> np.ndarray:
    """Signed distances (m) along n_C from the tangent plane to the measured surface at
    each footprint sample (positive toward the camera); NaN where there is no depth."""
    samples = footprint_samples(p_C, n_C, radius_m)
    h, w = depth.shape
    out = np.full(len(samples), np.nan)
    ahead = samples[:, 2] > 1e-6
    uvw = samples[ahead] @ np.asarray(K, dtype=float).T
    u = np.rint(uvw[:, 0] / uvw[:, 2]).astype(int)
    v = np.rint(uvw[:, 1] / uvw[:, 2]).astype(int)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    index = np.flatnonzero(ahead)[inside]
    # A 3x3 median evens out the sensor noise without reaching across the footprint.
    z = window_median_depth(depth, u[inside], v[inside], 1)
    has = np.isfinite(z)
    # The measured point: the sample's pixel's ray at the measured depth (eq. 1).
    uv1 = np.stack([u[inside][has], v[inside][has], np.ones(int(has.sum()))]).astype(float)
    measured = (np.linalg.solve(np.asarray(K, dtype=float), uv1) * z[has][None, :]).T
    n = np.asarray(n_C, dtype=float) / np.linalg.norm(n_C)
    out[index[has]] = (measured - np.asarray(p_C, dtype=float)) @ n
    return out


def _tangent_frame(n_C: np.ndarray) -> np.ndarray:
    """3x3 rows a, b, n: two tangent directions and the unit normal."""
    n = np.asarray(n_C, dtype=float) / np.linalg.norm(n_C)
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    a = np.cross(n, helper)
    a /= np.linalg.norm(a)
    return np.stack([a, np.cross(n, a), n])


def footprint_curvature_radius(depth: np.ndarray, *, K: np.ndarray, p_C: np.ndarray,
                               n_C: np.ndarray, radius_m: float,
                               near_C: np.ndarray | None = None,
                               max_points: int = CURVATURE_POINTS) -> float:
    """The smaller principal radius of curvature (m) of the measured surface within
    ``radius_m`` of p_C (see :func:`footprint_curvatures`); inf for a plane, NaN with too
    few points."""
    largest = abs(footprint_curvatures(depth, K=K, p_C=p_C, n_C=n_C, radius_m=radius_m,
                                       near_C=near_C, max_points=max_points)[0])
    if np.isnan(largest):
        return float("nan")
    return float("inf") if largest < 1e-9 else 1.0 / largest


def footprint_curvatures(depth: np.ndarray, *, K: np.ndarray, p_C: np.ndarray,
                         n_C: np.ndarray, radius_m: float,
                         near_C: np.ndarray | None = None,
                         max_points: int = CURVATURE_POINTS) -> tuple[float, float]:
    """The two principal curvatures (1/m, signed, the larger in magnitude first) of the
    measured surface within ``radius_m`` of p_C (see :func:`footprint_curvature_fit`)."""
    return footprint_curvature_fit(depth, K=K, p_C=p_C, n_C=n_C, radius_m=radius_m,
                                   near_C=near_C, max_points=max_points)[:2]


def footprint_curvature_fit(depth: np.ndarray, *, K: np.ndarray, p_C: np.ndarray,
                            n_C: np.ndarray, radius_m: float,
                            near_C: np.ndarray | None = None,
                            max_points: int = CURVATURE_POINTS
                            ) -> tuple[float, float, float, float]:
    """(k_first, k_second, their standard errors): the two principal curvatures (1/m,
    signed, the larger in magnitude first) of the measured surface within ``radius_m`` of
    p_C: a quadric d = a x^2 + b xy + c y^2 + e x + f y + g fitted in the tangent frame,
    refitted to its inliers and corrected for a circle's sag (exact on a cylinder or a
    sphere). The standard errors come from the inliers' residuals and the fit's
    design, as if the residuals were independent. All NaN with too few points.
    ``near_C``: the points about p_C (:func:`perception.encoding.points_near`), if
    already gathered; else about ``max_points`` of the patch's pixels are read."""
    p_C = np.asarray(p_C, dtype=float)
    if near_C is None:
        uvw = np.asarray(K, dtype=float) @ p_C
        near_C = points_near(depth, K=K, u=int(round(uvw[0] / uvw[2])),
                             v=int(round(uvw[1] / uvw[2])), p_C=p_C, radius_m=radius_m,
                             max_points=max_points)
    local = (near_C - p_C) @ _tangent_frame(n_C).T  # x, y in the plane, d along the normal
    # The footprint only: within the radius along the plane, and not another surface far
    # off it (a neighbour seen past an edge).
    keep = (np.hypot(local[:, 0], local[:, 1]) <= radius_m) & (np.abs(local[:, 2]) < radius_m)
    x, y, d = local[keep].T
    if len(d) < _MIN_FIT_POINTS:
        return (float("nan"),) * 4
    design = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], axis=1)
    # Two passes: the second measures d from the surface the first fitted (its height g
    # at p_C) rather than from p_C, whose depth is noisy (from p_C, over 2 cup radii, the
    # sag correction doubled the fit's scatter), starting from the first's curvature.
    coefficients, _, inliers, k = _refit_with_sag(design, d, np.ones(len(d), dtype=bool))
    d = d - coefficients[5]
    coefficients, target, inliers, k = _refit_with_sag(design, d, inliers, k=k)
    design, target, d = design[inliers], target[inliers], d[inliers]
    coefficients = np.linalg.lstsq(design, target, rcond=None)[0]
    # The errors, to first order in the depth noise: the target's noise is the depth's
    # times 1 - k d (its derivative in d; less on a convex surface's flanks, where the fit
    # learns most of the curvature), and the target's sag correction feeds the fitted
    # curvature back, which damps its scatter by 1 + g^T P d^2 / 2 (P: the least-squares
    # map to the quadratic coefficients, g: a curvature's gradient in them). The noise
    # comes from the residuals over their weights.
    weight = 1 - k * d
    residual = (target - design @ coefficients) / np.where(np.abs(weight) > 1e-6, weight, 1e-6)
    variance = float(residual @ residual) / max(len(target) - design.shape[1], 1)
    to_quadratic = (np.linalg.pinv(design.T @ design) @ design.T)[:3]
    sag_response = to_quadratic @ (d * d)
    (k_first, k_second), directions = _principal_curvatures(coefficients,
                                                            with_directions=True)
    # d k = v^T dH v for the Hessian H = [[2a, b], [b, 2c]] and its unit eigenvector v.
    gradients = [np.array([2 * v1 * v1, 2 * v1 * v2, 2 * v2 * v2]) for v1, v2 in directions]
    influence_first = (gradients[0] @ to_quadratic) * weight \
        / (1 + gradients[0] @ sag_response / 2)
    influence_second = (gradients[1] @ to_quadratic) * weight \
        - (gradients[1] @ sag_response / 2) * influence_first
    errors = [float(np.sqrt(variance * (influence @ influence)))
              for influence in (influence_first, influence_second)]
    return k_first, k_second, errors[0], errors[1]


def _refit_with_sag(design: np.ndarray, d: np.ndarray, inliers: np.ndarray, *,
                    k: float | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(coefficients, target, inliers, k): the quadric refitted to its inliers, each
    round's target corrected for the last round's circle sag (the first's for ``k``, the
    curvature to start from), until the curvature k settles."""
    target = d if k is None else d - k * d * d / 2
    last = k
    for _ in range(_FIT_ROUNDS):
        coefficients = np.linalg.lstsq(design[inliers], target[inliers], rcond=None)[0]
        # A circle of curvature k through the origin, tangent to the plane, satisfies
        # d - k d^2 / 2 = k x^2 / 2 exactly: fitting the quadric to that target instead
        # of d takes out the bias of a parabola fitted to a circle (13% low at 1.5
        # cup radii on a 20 mm cylinder).
        k = _principal_curvatures(coefficients)[0]
        target = d - k * d * d / 2
        residual = np.abs(target - design @ coefficients)
        spread = 1.4826 * np.median(residual[inliers])  # the residuals' robust sigma
        refit = residual <= max(_INLIER_SIGMAS * spread, _INLIER_FLOOR_M)
        if refit.sum() >= _MIN_FIT_POINTS:
            inliers = refit
        if last is not None and abs(k - last) <= _CONVERGED * abs(k):
            break
        last = k
    return coefficients, target, inliers, k


def _principal_curvatures(coefficients: np.ndarray, *, with_directions: bool = False):
    """The principal curvatures (signed, 1/m, the larger in magnitude first) of the
    quadric d = a x^2 + b xy + c y^2 + ... at the origin (and, ``with_directions``,
    their unit directions in the tangent plane, the same order)."""
    qa, qb, qc = coefficients[:3]
    curvatures, vectors = np.linalg.eigh(np.array([[2 * qa, qb], [qb, 2 * qc]]))
    order = (0, 1) if abs(curvatures[0]) >= abs(curvatures[1]) else (1, 0)
    first_two = (float(curvatures[order[0]]), float(curvatures[order[1]]))
    if with_directions:
        return first_two, [vectors[:, i] for i in order]
    return first_two


def lip_gap(k_first: float, k_second: float, *, radius_m: float, lip_samples: int) -> float:
    """The gap (m) the gripper's rim test finds on a surface of principal curvatures
    k_first, k_second (1/m) under a lip of ``radius_m``: the largest distance of its
    ``lip_samples`` lip points and the centre from their best-fit plane. Each lip point
    lies on the circle of its direction's normal curvature (Euler's formula), the first
    lip point along the first principal direction; inf where a curve is tighter than the
    lip."""
    angle = 2 * np.pi * np.arange(lip_samples) / lip_samples
    k = k_first * np.cos(angle) ** 2 + k_second * np.sin(angle) ** 2
    bend = np.abs(k) * radius_m
    if np.any(bend >= 1):
        return float("inf")
    sag = np.sign(k) * np.where(bend > 1e-9, (1 - np.sqrt(1 - bend ** 2))
                                / np.maximum(np.abs(k), 1e-12), 0.0)
    points = np.vstack([np.zeros(3), np.stack([radius_m * np.cos(angle),
                                               radius_m * np.sin(angle), sag], axis=1)])
    offsets = points - points.mean(axis=0)
    normal = np.linalg.svd(offsets)[2][2]
    return float(np.max(np.abs(offsets @ normal)))


def footprint_seals(depth: np.ndarray, *, K: np.ndarray, p_C: np.ndarray, n_C: np.ndarray,
                    radius_m: float, check: SealCheck,
                    near_C: np.ndarray | None = None) -> bool:
    """Whether the cup's footprint at p_C (normal n_C, camera frame) passes ``check``
    (``near_C``: the points about p_C, if already gathered for the normal)."""
    d = footprint_distances(depth, K=K, p_C=p_C, n_C=n_C, radius_m=radius_m)
    known = np.isfinite(d)
    if known.mean() < check.min_known or not known.any():
        return False
    if float(np.mean(np.abs(d[known]) <= check.tolerance_m)) < check.min_on_plane:
        return False
    if check.fits_curvature:
        patch_m = check.curvature_patch * radius_m
        k_first, k_second, error_first, error_second = footprint_curvature_fit(
            depth, K=K, p_C=p_C, n_C=n_C, radius_m=patch_m,
            near_C=near_C if patch_m == radius_m else None,
            max_points=check.curvature_points)
        if np.isnan(k_first):
            return True  # Too few points to fit: the on-plane test has judged it.
        if not curvatures_seal(k_first, k_second, radius_m=radius_m,
                               min_radius_m=check.min_radius_m,
                               max_lip_gap_m=check.max_lip_gap_m,
                               lip_samples=check.lip_samples):
            return False
        if check.bound_sigmas > 0:
            # The curvatures as tight as the fit's scatter allows, at the gripper's limits.
            tight = [np.copysign(abs(k) + check.bound_sigmas * error, k)
                     for k, error in ((k_first, error_first), (k_second, error_second))]
            return curvatures_seal(*tight, radius_m=radius_m,
                                   min_radius_m=check.bound_min_radius_m,
                                   max_lip_gap_m=check.bound_max_lip_gap_m,
                                   lip_samples=check.lip_samples)
    return True


def curvatures_seal(k_first: float, k_second: float, *, radius_m: float,
                    min_radius_m: float, max_lip_gap_m: float, lip_samples: int) -> bool:
    """Whether a surface of principal curvatures k_first (the larger in magnitude) and
    k_second (1/m) is no tighter than ``min_radius_m`` and leaves a lip of ``radius_m``
    a gap of at most ``max_lip_gap_m`` (see :func:`lip_gap`); a limit of 0 is no test."""
    if min_radius_m > 0 and max(abs(k_first), abs(k_second)) * min_radius_m > 1:
        return False
    return not (max_lip_gap_m > 0 and lip_gap(k_first, k_second, radius_m=radius_m,
                                              lip_samples=lip_samples) > max_lip_gap_m)
