"""Relabels a dataset's objects with the gripper's current seal rules.

    python -m station.datagen.relabel --data DIR [--workers 1] [--all | --families NAME ...]

The graspable masks follow the gripper's seal test (:mod:`station.datagen.physics_labels`).
When that test changes for meshes (as when their curvature came to be judged from the
lip's hit points rather than from facet normals), the labels of a dataset made before
are stale. Re-rendering is not needed: each scene file keeps the ground-truth depth,
the per-pixel object label, the object specs and their poses. This rebuilds each
scene's geometry (the tote and the objects welded where they lay), reruns the label
test on the pixels of the objects whose collision geometry is a mesh, and rewrites the
scene's mask with the other objects' labels unchanged (their rules did not change).
``--all`` relabels every object (a dataset made before the labels' one-pixel trim);
``--families ellipsoid`` the objects of the named families (the ellipsoids of a
dataset made before the seal test's rays stopped missing them, below).

Rules versions: ``mesh-points-curvature-1`` judged meshes from their lip's hit
points; ``seal-rays-cross-2`` counts a ray that steps inside a surface as a hit
(Drake's distance to an ellipsoid is inexact by ~0.1 mm near it, so rays used to
step back and forth across it and miss: an ellipsoid's labels came out speckled,
with about a third of its graspable pixels lost). Other shapes are unchanged by it.

Resumable: the scenes done are listed in ``relabel.json`` in the dataset, with the
rules' version; each scene file is replaced atomically.
"""

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from pydrake.geometry import Convex, Mesh
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant
from pydrake.systems.framework import DiagramBuilder

from perception.errors import PerceptionError, cli_entry
from perception.scene_files import SCENARIO_SNAPSHOT, object_family, read_scene, write_npz
from station.datagen.dataset import label_params, label_tilt
from station.datagen.physics_labels import label_tester, physics_mask
from station.objects import FAMILIES, add_welded_bin, object_sdf, spec_from_dict
from station.scenario import Scenario, load_scenario

# Bumped whenever the seal rules change; scenes relabelled with an older version are
# done again.
RULES_VERSION = "seal-rays-cross-4"
RECORD = "relabel.json"
# What a scene file must hold to be relabelled (the first, cylinder-only generator's
# scenes lack the object specs).
_NEEDED = ("objects_json", "object_poses", "object_specs", "depth_ground_truth", "label",
           "mask", "K", "X_WC")


def scene_geometry(scenario: Scenario, scene: dict[str, np.ndarray]):
    """(query object, geometry ids of each object by its label index, the label indices of
    the objects whose geometry is a mesh) for a saved scene."""
    missing = [key for key in _NEEDED if key not in scene]
    if missing:
        raise PerceptionError(f"expected the scene arrays {', '.join(_NEEDED)}, but "
                              f"{', '.join(missing)} are missing", key=missing[0])
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(scenario.plant_config, builder)
    parser = Parser(plant)
    add_welded_bin(plant, "tote", scenario.bin)
    records = json.loads(str(scene["objects_json"]))
    bodies = {}
    for record, X_WO, label_index in zip(records, scene["object_poses"],
                                         scene["object_specs"][:, 3].astype(int), strict=True):
        spec = spec_from_dict(record)
        path = record.get("path")
        if path and not Path(path).is_file():
            raise PerceptionError(f"the mesh file {path} of object {spec.name} is gone; "
                                  "regenerate the dataset", key="objects_json")
        (instance,) = parser.AddModelsFromString(
            object_sdf(spec, friction=scenario.clutter.friction), "sdf")
        body = plant.GetBodyByName(spec.name, instance)
        plant.WeldFrames(plant.world_frame(), body.body_frame(), RigidTransform(X_WO))
        bodies[int(label_index)] = body
    plant.Finalize()
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    query = scene_graph.get_query_output_port().Eval(
        scene_graph.GetMyContextFromRoot(context))
    inspector = query.inspector()
    geometries_of = {i: set(plant.GetCollisionGeometriesForBody(b)) for i, b in bodies.items()}
    meshes = {i for i, ids in geometries_of.items()
              if any(isinstance(inspector.GetShape(g), Convex | Mesh) for g in ids)}
    # The diagram owns the query's geometry: keep it alive with the query.
    return query, geometries_of, meshes, diagram


def relabel_scene(scenario: Scenario, scene: dict[str, np.ndarray], *,
                  every_object: bool = False,
                  families: list[str] | None = None) -> tuple[np.ndarray, dict]:
    """(the scene's new mask, counts of positive pixels before and after on the objects
    relabelled: the meshes, with ``every_object`` all objects, or with ``families``
    those of the named families)."""
    query, geometries_of, chosen, _diagram = scene_geometry(scenario, scene)  # the meshes
    if every_object:
        chosen = set(geometries_of)
    elif families:
        records = json.loads(str(scene["objects_json"]))
        chosen = {int(i) for record, i in zip(records, scene["object_specs"][:, 3],
                                              strict=True)
                  if object_family(record) in families}
    mask = np.asarray(scene["mask"]).copy()
    label = np.asarray(scene["label"])
    on_chosen = np.isin(label, sorted(chosen))
    before = int(mask[on_chosen].sum())
    if chosen:
        tester = label_tester(scenario.suction, label_params(scenario),
                              {g: i for i, ids in geometries_of.items() for g in ids})
        fresh = physics_mask(query=query, depth=scene["depth_ground_truth"], label=label,
                             K=scene["K"], X_WC=scene["X_WC"], tester=tester,
                             geometries_of=geometries_of, params=label_params(scenario),
                             max_tilt_deg=label_tilt(scenario), bodies=chosen)
        mask[on_chosen] = fresh[on_chosen]
    return mask, {"pixels": int(on_chosen.sum()), "before": before,
                  "after": int(mask[on_chosen].sum())}


def _rules(every_object: bool, families: list[str] | None = None) -> str:
    if every_object:
        return RULES_VERSION + "+all"
    return RULES_VERSION + (f"+families:{','.join(sorted(families))}" if families else "")


def _read_record(data: Path, rules: str) -> set[str]:
    path = data / RECORD
    if not path.is_file():
        return set()
    record = json.loads(path.read_text())
    return set(record.get("done", [])) if record.get("rules") == rules else set()


def _write_record(data: Path, done: set[str], rules: str) -> None:
    temporary = data / f".{RECORD}.tmp"
    temporary.write_text(json.dumps({"rules": rules, "done": sorted(done)}))
    temporary.replace(data / RECORD)


_WORKER_SCENARIO: Scenario | None = None


def _init_worker(scenario_path: str) -> None:
    global _WORKER_SCENARIO
    _WORKER_SCENARIO = load_scenario(scenario_path)


def _relabel_file(job: tuple[str, bool, list[str] | None]) -> dict:
    assert _WORKER_SCENARIO is not None
    path, every_object, families = job
    scene = read_scene(path)
    try:
        mask, counts = relabel_scene(_WORKER_SCENARIO, scene, every_object=every_object,
                                     families=families)
    except PerceptionError as error:
        raise PerceptionError(error.message, path=path, key=error.key) from None
    if not np.array_equal(mask, scene["mask"]):
        write_npz(Path(path), {**scene, "mask": mask.astype(np.uint8)})
    return counts


def relabel_dataset(data: str | Path, *, workers: int = 1, every_object: bool = False,
                    families: list[str] | None = None, progress=None) -> dict:
    """Relabels every scene of the dataset not yet done with these rules (the meshes,
    ``every_object``, or the objects of ``families``); returns totals."""
    data = Path(data)
    index_path = data / "index.json"
    if not index_path.is_file():
        raise PerceptionError("expected a dataset's index.json", path=str(index_path))
    snapshot = data / SCENARIO_SNAPSHOT
    if not snapshot.is_file():
        raise PerceptionError("expected the dataset's scenario copy", path=str(snapshot))
    if workers < 1:
        raise PerceptionError(f"expected at least 1 worker, got {workers}", key="--workers")
    unknown = sorted(set(families or ()) - set(FAMILIES))
    if unknown:  # A misspelt family would relabel nothing and record the set as done.
        raise PerceptionError(f"expected families among {', '.join(FAMILIES)}, got "
                              f"{', '.join(unknown)}", key="--families")
    load_scenario(snapshot)  # A bad snapshot fails here, in one line, before any work.
    files = [entry["file"] for entry in json.loads(index_path.read_text())["scenes"]]
    rules = _rules(every_object, families)
    done = _read_record(data, rules)
    todo = [f for f in files if f not in done]
    totals = {"scenes": len(todo), "pixels": 0, "before": 0, "after": 0}
    start = time.perf_counter()
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"),
                             initializer=_init_worker, initargs=(str(snapshot),)) as pool:
        for i, (file, counts) in enumerate(zip(
                todo, pool.map(_relabel_file, [(str(data / f), every_object, families)
                                               for f in todo]),
                strict=True)):
            for key in ("pixels", "before", "after"):
                totals[key] += counts[key]
            done.add(file)
            _write_record(data, done, rules)
            if progress:
                progress(i + 1, len(todo), time.perf_counter() - start)
    totals["seconds"] = time.perf_counter() - start
    return totals


@cli_entry
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m station.datagen.relabel",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, help="the dataset directory")
    parser.add_argument("--workers", type=int, default=1, help="processes (default 1)")
    choice = parser.add_mutually_exclusive_group()
    choice.add_argument("--all", action="store_true",
                        help="relabel every object, not only the meshes")
    choice.add_argument("--families", nargs="+", metavar="NAME",
                        help="relabel the objects of these families (e.g. ellipsoid)")
    args = parser.parse_args(argv)

    def progress(done: int, total: int, elapsed: float) -> None:
        rate = done / max(elapsed, 1e-9)
        print(f"\r{done}/{total} scenes, {rate:.2f} scenes/s, "
              f"{(total - done) / max(rate, 1e-9):.0f} s left", end="", file=sys.stderr,
              flush=True)

    totals = relabel_dataset(args.data, workers=args.workers, every_object=args.all,
                             families=args.families, progress=progress)
    print(file=sys.stderr)
    share = lambda n: n / max(totals["pixels"], 1)  # noqa: E731
    print(f"{totals['scenes']} scenes relabelled in {totals['seconds']:.0f} s "
          f"({totals['scenes'] / max(totals['seconds'], 1e-9):.2f} scenes/s); positive share of "
          f"the relabelled objects' pixels {share(totals['before']):.3f} -> "
          f"{share(totals['after']):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
