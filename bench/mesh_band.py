"""`python -m bench.mesh_band`: what the coarse-to-fine decoder evaluation saves and costs on the benchmark room.

For every object the served pipeline detects in ``bench.scene.room()`` (its own detections and embeddings), the
decoder is evaluated on the dense 32^3 grid and by ``scene_objects.coarse_to_fine_values`` with 0 or 1 dilation
cells, each with and without growing the band (served: 0, grown); reported per variant: decoder queries per
object, grid signs that differ from the dense grid, the time of the decoder evaluation, and the mean point-to-mesh
distance of the in-box scan points (as in ``model_core.evaluate scene``, whose meshes come from the dense grid).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from bench._cli import at_least
from bench.scene import ROOT, room
from model_core.evaluate.scene import point_to_mesh_distance
from model_core.geometry.boxes import Box3D, points_in_box
from model_core.pipelines.scene import ScenePipeline
from model_core.pipelines.scene_objects import coarse_to_fine_values, grid_points, mesh_from_grid


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.mesh_band", description=__doc__.splitlines()[0])
    p.add_argument("--models", type=Path, default=ROOT / "models")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--resolution", type=int, default=32)
    a = p.parse_args(argv)
    at_least(p, a, threads=1, resolution=2)
    pipe = ScenePipeline(a.models, threads=a.threads)
    pts = room()
    det = pipe.detect(pts, 0.5, 64)
    z = pipe.embed(pts[:, :3], det["boxes"], det["features"])
    r, ext = a.resolution, pipe.extent
    variants = {"dense": None, "band, dilate 1": (1, False), "band, dilate 0": (0, False),
                "band, dilate 0, grown": (0, True), "band, dilate 1, grown": (1, True)}
    stats = {name: {"queries": 0, "flips": 0, "seconds": 0.0, "p2m": []} for name in variants}
    for k in range(len(z)):
        zz = z[k][None].astype(np.float32)

        def field(q: np.ndarray, zz: np.ndarray = zz) -> np.ndarray:
            return pipe.decoder.run({"queries": q[None].astype(np.float32), "z": zz})[0][0]

        box = det["boxes"][k]
        in_box = pts[points_in_box(pts[:, :3].astype(np.float64), Box3D.from_array(box)), :3].astype(np.float64)
        dense = None
        for name, band in variants.items():
            t = time.perf_counter()
            if band is None:
                values, n = np.asarray(field(grid_points(r, ext)), dtype=np.float32), r**3
                dense = values
            else:
                values, n = coarse_to_fine_values(field, r, ext, dilate=band[0], grow=band[1])
            s = stats[name]
            s["seconds"] += time.perf_counter() - t
            s["queries"] += n
            s["flips"] += int(np.sum(np.sign(values) != np.sign(dense)))
            mesh = mesh_from_grid(values, box, ext)
            if len(mesh.faces) and len(in_box):
                s["p2m"].append(point_to_mesh_distance(in_box, mesh))
    n_obj = max(len(z), 1)
    print(f"{len(z)} objects, {r}^3 grid, {a.threads} threads\n")
    print("| decoder evaluation | queries / object | grid signs differing from dense | decoder time / object (ms) "
          "| point-to-mesh (mm) |\n|---|---|---|---|---|")
    for name, s in stats.items():
        p2m = f"{1e3 * np.mean(s['p2m']):.1f}" if s["p2m"] else "- (no mesh)"  # (np.mean of nothing: nan)
        print(f"| {name} | {s['queries'] / n_obj:.0f} | {s['flips'] / (n_obj * r**3):.3%} | "
              f"{1e3 * s['seconds'] / n_obj:.0f} | {p2m} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
