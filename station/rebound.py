"""How an object dropped on the drop bin's floor rebounds, with the station's contact model.

    python -m station.rebound [SCENARIO.yaml] [--rigid-bin] [--heights ...] [--tilts ...]

Drops a lying cylinder (by default 59 g, r 27.7 mm, 89 mm long: one that household seed 19
flung out of the drop bin) from each height (of its lowest point above the floor) at each
tilt of its axis, and prints the impact speed and the rebound's kinetic energy over the
impact's. A real object loses energy in a bounce (ratio < 1); a ratio above 1 is energy the
discrete contact gave it. The plant, the objects' friction and the bin are the scenario's
(default: the station's defaults): its drop bin (compliant, ``drop_bin.compliant_modulus``),
or with ``--rigid-bin`` a rigid one, as the tote is: on the rigid floor about a third of
such drops gain energy, some tens of times over.
"""

import argparse
import copy
import math
from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from station.errors import cli_entry
from station.objects import CylinderSpec, add_welded_bin, object_sdf
from station.scenario import Scenario, load_scenario

_SAMPLE_S = 0.002  # how often the velocity is read (s)


@dataclass
class Rebound:
    """One drop: its height (m), tilt (deg), impact speed (m/s) and energy ratio."""

    height_m: float
    tilt_deg: float
    impact_speed: float
    energy_ratio: float  # the rebound's largest kinetic energy over the impact's


def drop(spec: CylinderSpec, *, height_m: float, tilt_deg: float, scenario: Scenario,
         duration_s: float = 0.8) -> Rebound:
    """Drops the cylinder (axis level, then tilted by tilt_deg) on the floor of the
    scenario's drop bin, in the scenario's plant."""
    builder = DiagramBuilder()
    plant, _ = AddMultibodyPlant(scenario.plant_config, builder)
    bin_config = scenario.drop_bin
    add_welded_bin(plant, "drop_bin", bin_config)
    (instance,) = Parser(plant).AddModelsFromString(
        object_sdf(spec, friction=scenario.clutter.friction), "sdf")
    plant.Finalize()
    body = plant.GetBodyByName(spec.name, instance)
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyContextFromRoot(context)
    tilt = math.radians(tilt_deg)
    # Lowest point of the tilted cylinder below its centre.
    reach = spec.radius * math.cos(tilt) + 0.5 * spec.length * math.sin(tilt)
    p_WO = bin_config.pose.GetDeterministicValue().translation() + [
        0.0, 0.0, bin_config.floor_thickness + reach + height_m]
    plant.SetFreeBodyPose(plant_context, body,
                          RigidTransform(RollPitchYaw(math.pi / 2, tilt, 0.3), p_WO))
    inertia = np.diag(spec.inertia_diagonal())
    simulator = Simulator(diagram, context)
    impact_energy = impact_speed = None
    rebound_energy, rebounding = 0.0, False
    t = 0.0
    while t < duration_s:
        t += _SAMPLE_S
        simulator.AdvanceTo(t)
        V_WO = plant.EvalBodySpatialVelocityInWorld(plant_context, body)
        v, w = V_WO.translational(), V_WO.rotational()
        R_WO = plant.EvalBodyPoseInWorld(plant_context, body).rotation().matrix()
        w_O = R_WO.T @ w
        energy = 0.5 * spec.mass * float(v @ v) + 0.5 * float(w_O @ inertia @ w_O)
        if not rebounding and v[2] < -0.1 and energy > (impact_energy or 0.0):
            impact_energy, impact_speed = energy, -float(v[2])  # the fastest fall
        elif impact_energy is not None and v[2] > 0.05:
            rebounding = True
        if rebounding:
            rebound_energy = max(rebound_energy, energy)
    if impact_energy is None:
        raise RuntimeError(f"the cylinder never fell (height {height_m} m)")
    return Rebound(height_m, tilt_deg, impact_speed, rebound_energy / impact_energy)


def _positive(text: str) -> float:
    value = float(text)
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text}")
    return value


def _tilt(text: str) -> float:
    value = float(text)
    if not 0.0 <= value < 90.0:
        raise argparse.ArgumentTypeError(f"expected a tilt in [0, 90) degrees, got {text}")
    return value


@cli_entry
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m station.rebound",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("scenario", nargs="?", default=None,
                        help="scenario YAML whose plant, friction and drop bin to use "
                             "(default: the station's defaults)")
    parser.add_argument("--heights", type=_positive, nargs="+", default=[0.1, 0.2, 0.3],
                        help="drop heights of the lowest point above the floor (m)")
    parser.add_argument("--tilts", type=_tilt, nargs="+", default=[0.0, 20.0],
                        help="tilts of the cylinder's axis from level (deg)")
    parser.add_argument("--rigid-bin", action="store_true",
                        help="a rigid bin (as the tote) instead of the station's drop bin")
    parser.add_argument("--time-step", type=_positive, default=None,
                        help="plant time step (s; default: the scenario's)")
    parser.add_argument("--radius", type=_positive, default=0.0277, help="cylinder radius (m)")
    parser.add_argument("--length", type=_positive, default=0.089, help="cylinder length (m)")
    parser.add_argument("--mass", type=_positive, default=0.059, help="cylinder mass (kg)")
    args = parser.parse_args(argv)
    spec = CylinderSpec("cylinder", args.radius, args.length, args.mass, (0.8, 0.2, 0.2, 1.0))
    scenario = load_scenario(args.scenario) if args.scenario else copy.deepcopy(Scenario())
    if args.rigid_bin:
        scenario.drop_bin.compliant_modulus = None
    if args.time_step is not None:
        scenario.plant_config.time_step = args.time_step
    modulus = scenario.drop_bin.compliant_modulus
    kind = "rigid" if modulus is None else f"compliant, {modulus:g} Pa"
    print(f"{spec.mass * 1e3:.0f} g cylinder, r {spec.radius * 1e3:.1f} mm, "
          f"{spec.length * 1e3:.0f} mm long, on a {kind} bin floor, "
          f"{scenario.plant_config.time_step * 1e3:g} ms plant step")
    print("| drop height (m) | tilt (deg) | impact speed (m/s) | rebound energy / impact energy |")
    print("|---|---|---|---|")
    for height in args.heights:
        for tilt in args.tilts:
            r = drop(spec, height_m=height, tilt_deg=tilt, scenario=scenario)
            flag = " (energy gained)" if r.energy_ratio > 1.0 else ""
            print(f"| {height:.2f} | {tilt:.0f} | {r.impact_speed:.2f} | "
                  f"{r.energy_ratio:.2f}{flag} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
