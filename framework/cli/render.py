"""``drlab render MESH --rig R --passes P --out DIR``: EXR per view and pass, PNG previews and
``manifest.json``; written to a temporary folder and moved into place only when all succeeded."""

from __future__ import annotations

import json
import shutil
import tempfile
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from drlab.framework.cli.args import ArgumentParser
from drlab.framework.errors import DrlabInputError


def load_mesh_arg(spec: str):
    """`builtin:face` or a .obj/.ply path -> (Mesh, pivots in the mesh's coordinates or None)."""
    if spec.startswith("builtin:"):
        what = spec.split(":", 1)[1]
        if what != "face":
            raise DrlabInputError(f"{spec}: unknown built-in mesh (available: builtin:face)")
        from drlab.framework.faces.builtin import builtin_face

        fm = builtin_face()
        pivots = {k: v.detach().cpu().numpy() for k, v in fm.pivots.items()}
        return fm.mesh(), pivots
    from drlab.framework.geometry.mesh import load_mesh

    return load_mesh(spec), None


def _parse_render_args(argv):
    from drlab.framework.render.settings import PASSES

    p = ArgumentParser(
        prog="drlab render",
        description="Render a mesh through a camera rig: one float32 EXR per view and pass, "
        "sRGB PNG previews and manifest.json (cameras in the input mesh's coordinates).",
    )
    p.add_argument("mesh", help="a .obj or .ply file, or builtin:face")
    p.add_argument(
        "--rig",
        default="front",
        help="front (one view on +z), orbit:N (N views around y), hierarchical (LeGO's 4 part, "
        "3 close-up and 3 full views)",
    )
    p.add_argument("--passes", default="normals,mask", help="comma-separated: " + ", ".join(PASSES))
    p.add_argument("--res", type=int, default=128, help="pixels per side of every view (4-4096)")
    p.add_argument("--spp", type=int, default=4, help="samples per pixel (1-4096)")
    p.add_argument(
        "--sppp", type=int, default=1, help="projective samples per pixel (silhouette gradients)"
    )
    p.add_argument("--out", required=True, help="output folder (new or empty)")
    a = p.parse_args(argv)

    passes = [s.strip() for s in a.passes.split(",") if s.strip()]
    bad = [s for s in passes if s not in PASSES]
    if bad or not passes:
        raise DrlabInputError(
            f"--passes: unknown pass {', '.join(bad) or '(none)'}; available: {', '.join(PASSES)}"
        )
    if not 4 <= a.res <= 4096:
        raise DrlabInputError(f"--res {a.res}: must be between 4 and 4096")
    if not 1 <= a.spp <= 4096:
        raise DrlabInputError(f"--spp {a.spp}: must be between 1 and 4096")
    if not 1 <= a.sppp <= 4096:
        raise DrlabInputError(f"--sppp {a.sppp}: must be between 1 and 4096")
    out = Path(a.out)
    if out.exists() and not out.is_dir():
        raise DrlabInputError(f"--out {out}: exists and is not a directory")
    return a, passes, out


def studio_lights(norm) -> list:
    """One key light (front, right, above) placed in the mesh's normalised frame and mapped to
    input coordinates; its intensity scales with the squared distance so a surface facing it
    has a radiance of about 0.4 for albedo 0.5. (One light: with several, each sample picks one
    at random and the image gets noisy at low spp.)"""
    from drlab.framework.render.settings import PointLight

    s2 = 1.0 / float(norm.scale) ** 2
    lights = []
    for pos, power in (((1.2, 1.5, 3.0), 30.0),):
        p = norm.invert(np.asarray(pos, np.float64)[None])[0]
        lights.append(PointLight(tuple(float(x) for x in p), (power * s2,) * 3))
    return lights


def render_to_dir(
    mesh, pivots, mesh_spec: str, rig: str, passes, res: int, spp: int, sppp: int, out: Path
) -> dict:
    """Render `mesh` through a rig and write EXRs, PNG previews and manifest.json into `out`.

    The rig is placed in the mesh's normalised frame and mapped back, so cameras and depth are
    in the input mesh's coordinates. Files are written to a temporary folder first and moved
    into `out` only when everything succeeded.
    """
    import numpy as np
    import torch

    from drlab.framework.geometry.mesh import normalization_for
    from drlab.framework.imaging.files import write_exr, write_png_preview
    from drlab.framework.render.mesh_renderer import MeshRenderer
    from drlab.framework.render.rigs import parse_rig
    from drlab.framework.render.settings import RenderSettings

    norm = normalization_for(mesh.vertices)
    pivots_n = (
        None
        if pivots is None
        else {k: norm.apply(np.asarray(v, np.float64)[None])[0] for k, v in pivots.items()}
    )
    try:
        cams = [c.unnormalized(norm) for c in parse_rig(rig, res, pivots_n)]
    except ValueError as exc:
        raise DrlabInputError(f"--rig: {exc}") from None
    if "segments" in passes and (mesh.labels is None or not mesh.label_names):
        raise DrlabInputError(
            f"{mesh_spec}: the segments pass needs per-vertex labels, and this mesh has none"
        )
    renderer = MeshRenderer(
        mesh.faces,
        mesh.n_vertices,
        cams,
        passes,
        labels=mesh.labels,
        label_names=mesh.label_names,
        uvs=mesh.uvs,
        lights=studio_lights(norm),
        settings=RenderSettings(spp=spp, sppp=sppp),
    )
    with torch.no_grad():
        images = renderer.render(torch.as_tensor(np.asarray(mesh.vertices), dtype=torch.float32))
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        views = []
        for cam, imgs in zip(cams, images):
            files = {}
            for pname in passes:
                img = imgs[pname].detach().cpu().numpy()
                chans = list(mesh.label_names) if pname == "segments" else None
                fname = f"{cam.name}_{pname}.exr"
                write_exr(tmp / fname, img, chans)
                write_png_preview(
                    tmp / f"{cam.name}_{pname}.png",
                    img,
                    pname if pname in ("normals", "depth", "segments") else "linear",
                )
                files[pname] = fname
            views.append({**cam.as_dict(), "files": files, "level": cam.level})
        manifest = {
            "mesh": mesh_spec,
            "normalization": norm.as_dict(),
            "rig": rig,
            "passes": list(passes),
            "spp": spp,
            "label_names": list(mesh.label_names) if mesh.labels is not None else [],
            "views": views,
        }
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2))
        out.mkdir(parents=True, exist_ok=True)
        for f in tmp.iterdir():
            shutil.move(str(f), out / f.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return manifest


def cmd_render(argv: Sequence[str]) -> int:
    a, passes, out = _parse_render_args(argv)
    mesh, pivots = load_mesh_arg(a.mesh)
    t = time.perf_counter()
    manifest = render_to_dir(mesh, pivots, a.mesh, a.rig, passes, a.res, a.spp, a.sppp, out)
    print(
        f"wrote {len(manifest['views'])} views x {len(passes)} passes to {out} "
        f"({time.perf_counter() - t:.1f} s); manifest: {out / 'manifest.json'}"
    )
    return 0
