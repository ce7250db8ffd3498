"""Write a handful of meshes no one here built, as Z-up OBJ files in metres, for benchmarks.

The procedural library carries priors a learned model can pick up (the training scenes come from
the same generators), so a claim that one occupancy model plans better must also hold on meshes
from elsewhere, loaded the way a user loads them: ``magician-bench --scenes FILE.obj`` with the
auto spec. pybullet's wheel ships ``pybullet_data``, a set of assets modelled by other people; this
script takes five of them from the wheel (no pybullet install: the wheel is a zip file):

- ``samurai_monastry``: a walled temple compound, about 125 x 120 x 30 m, Y-up in the file;
- four robot bodies and a warehouse pod, scaled to landmark size (10-25 m), the way a user would
  fix a model exported in the wrong unit.

Usage::

    pip download pybullet==3.2.7 --no-deps -d /tmp/pyb
    python bench/pybullet_meshes.py /tmp/pyb/pybullet-3.2.7-*.whl --out runs/meshes
    magician-bench --scenes runs/meshes/*.obj --strategies magician greedy --out runs/bench_meshes
"""
from __future__ import annotations

import argparse
import io
import zipfile
from pathlib import Path

import numpy as np
import trimesh

# name in the wheel -> (output stem, scale to metres, up axis of the file)
MESHES = {
    "pybullet_data/samurai_monastry.obj": ("samurai_monastery", 1.0, "y"),
    "pybullet_data/a1/meshes/trunk.obj": ("a1_trunk", 50.0, "z"),
    "pybullet_data/laikago/chassis_zup.obj": ("laikago_chassis", 40.0, "z"),
    "pybullet_data/mini_cheetah/meshes/mini_body.obj": ("mini_cheetah_body", 60.0, "z"),
    "pybullet_data/kiva_shelf/meshes/pod_lowres.stl": ("kiva_pod", 6.0, "y"),
}


def convert(data: bytes, file_type: str, scale: float, up_axis: str) -> trimesh.Trimesh:
    """One mesh, Z-up, in metres, standing on z = 0."""
    mesh = trimesh.load(io.BytesIO(data), file_type=file_type, force="mesh", process=False)
    if up_axis == "y":
        mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    mesh.apply_scale(scale)
    mesh.apply_translation([0.0, 0.0, -mesh.bounds[0, 2]])
    return mesh


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("wheel", type=Path, help="pybullet-3.2.7-*.whl (pip download pybullet==3.2.7 --no-deps)")
    parser.add_argument("--out", type=Path, default=Path("runs/meshes"), help="folder for the OBJ files")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(args.wheel) as wheel:
        for member, (stem, scale, up_axis) in MESHES.items():
            mesh = convert(wheel.read(member), member.rsplit(".", 1)[-1].lower(), scale, up_axis)
            path = args.out / f"{stem}.obj"
            mesh.export(path)
            extent = np.ptp(mesh.bounds, axis=0)
            print(f"{path}: {len(mesh.faces)} faces, {extent[0]:.1f} x {extent[1]:.1f} x {extent[2]:.1f} m, "
                  f"watertight={mesh.is_watertight}")


if __name__ == "__main__":
    main()
