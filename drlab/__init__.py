"""drlab: differentiable-rendering experiments for 3D faces and skin (Mitsuba 3 / Dr.Jit + PyTorch).

The curated API (everything else lives in the subpackages, one concept per folder)::

    from drlab import MeshRenderer, RenderSettings, Camera, hierarchical_rig, builtin_face
    face = builtin_face()
    renderer = MeshRenderer(face.faces, face.n_vertices, hierarchical_rig(), ["normals", "mask"])

Subpackages: `drlab.framework` (render core `render`, `geometry`, `faces`, `imaging`, experiment
infrastructure `lab`, `cli`, generic `bench`es), `drlab.scenes` (scene builders), `drlab.losses`
(generic losses and metrics), `drlab.runs` (the reference experiments, one package per method).

Names are imported on first use, so ``import drlab`` does not start Mitsuba.
"""

from __future__ import annotations

import importlib
import os

# torch's OpenMP workers must not spin between parallel regions or they starve Dr.Jit's
# threads (10x slower renders measured); this only works before torch is imported
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

# one CPU code path for MKL, oneDNN, ATen and OpenBLAS (AVX2), so trained networks and fits give
# the same numbers on Intel and AMD machines; read when those libraries start, like the above
from drlab.framework import numerics as _numerics  # noqa: E402  (light: os and platform only)

_numerics.pin()

# large blocks kept in glibc's heap, not mapped and zeroed anew at every allocation (a LeGO step
# allocates dozens of 14-41 MB blocks: about 15 % of its time went to page faults)
from drlab.framework import allocator as _allocator  # noqa: E402  (ctypes only)

_allocator.keep_large_blocks()

__version__ = "0.2.0"

# public name -> module that defines it
_API = {
    # render core
    "MeshRenderer": "drlab.framework.render.mesh_renderer",
    "render_many": "drlab.framework.render.mesh_renderer",
    "RenderSettings": "drlab.framework.render.settings",
    "PointLight": "drlab.framework.render.settings",
    "DiffScene": "drlab.framework.render.diff_scene",
    "PASSES": "drlab.framework.render.settings",
    "Camera": "drlab.framework.render.cameras",
    "look_at": "drlab.framework.render.cameras",
    "front_rig": "drlab.framework.render.rigs",
    "orbit_rig": "drlab.framework.render.rigs",
    "hierarchical_rig": "drlab.framework.render.rigs",
    "HierarchicalRigConfig": "drlab.framework.render.rigs",
    # geometry and faces
    "Mesh": "drlab.framework.geometry.mesh",
    "load_mesh": "drlab.framework.geometry.mesh",
    "save_mesh": "drlab.framework.geometry.mesh",
    "arap_deform": "drlab.framework.geometry.arap",
    "FaceModel": "drlab.framework.faces.model",
    "builtin_face": "drlab.framework.faces.builtin",
    "load_flame": "drlab.framework.faces.flame",
    # images
    "read_exr": "drlab.framework.imaging.files",
    "write_exr": "drlab.framework.imaging.files",
    # experiments and extension points
    "experiment": "drlab.framework.lab.experiment",
    "RunContext": "drlab.framework.lab.experiment",
    "register_loss": "drlab.framework.lab.registry",
    "register_scene": "drlab.framework.lab.registry",
    "get_loss": "drlab.framework.lab.registry",
    "get_scene": "drlab.framework.lab.registry",
    "DrlabInputError": "drlab.framework.errors",
}

__all__ = sorted(_API) + ["__version__"]


_SUBPACKAGES = ("framework", "scenes", "losses", "runs")


def __getattr__(name: str):
    if name in _SUBPACKAGES:  # `drlab.runs` works without an explicit import
        return importlib.import_module(f"drlab.{name}")
    module = _API.get(name)
    if module is None:
        raise AttributeError(f"module 'drlab' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return __all__
