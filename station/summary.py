"""Run summaries: where each object ended up, and whether it is in a bin."""

import numpy as np
from pydrake.math import RollPitchYaw
from pydrake.systems.framework import Context

from station.bins import BinConfig, bin_region
from station.build import StationHandles


def in_bin(p_WO: np.ndarray, config: BinConfig, *, margin: float = 0.0) -> bool:
    """Whether a point lies inside a bin's walls, from its floor to a pile above its rim."""
    return bin_region(config).contains(p_WO, margin=margin)


def object_report(handles: StationHandles, plant_context: Context, *, tote: BinConfig,
                  drop_bin: BinConfig) -> list[dict]:
    """Pose, speed and location (tote, drop_bin or elsewhere) of every cylinder."""
    plant = handles.plant
    report = []
    for spec, body in zip(handles.objects, handles.object_bodies, strict=True):
        entry = {
            "name": spec.name,
            "family": spec.family,
            **{key: _rounded(value) for key, value in spec.size().items()},
            "mass_kg": round(spec.mass, 6),
        }
        X_WO = plant.EvalBodyPoseInWorld(plant_context, body)
        V_WO = plant.EvalBodySpatialVelocityInWorld(plant_context, body)
        if not (np.isfinite(X_WO.GetAsMatrix4()).all()
                and np.isfinite(V_WO.get_coeffs()).all()):  # A diverged body: no pose.
            report.append({**entry, "p_WO": None, "quaternion_wxyz": None, "rpy_deg": None,
                           "speed_m_per_s": None, "location": "elsewhere"})
            continue
        p = X_WO.translation()
        where = "tote" if in_bin(p, tote) else "drop_bin" if in_bin(p, drop_bin) else "elsewhere"
        report.append({
            **entry,
            "p_WO": [round(float(v), 6) for v in p],
            "quaternion_wxyz": [round(float(v), 6) for v in X_WO.rotation().ToQuaternion().wxyz()],
            "rpy_deg": [round(float(np.degrees(v)), 3)
                        for v in RollPitchYaw(X_WO.rotation()).vector()],
            "speed_m_per_s": round(float(np.linalg.norm(V_WO.translational())), 6),
            "location": where,
        })
    return report


def _rounded(value):
    if isinstance(value, float):
        return round(value, 6)
    if isinstance(value, list):
        return [round(float(v), 6) for v in value]
    return value
