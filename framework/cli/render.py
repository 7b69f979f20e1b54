"""``drlab render MESH --rig R --passes P --out DIR [--overwrite]``: EXR per view and pass, PNG
previews and ``manifest.json``; written to a temporary folder and moved into place only when all
succeeded.

``--out`` must be new or empty. ``--overwrite`` replaces an earlier render in DIR: after the new
render has succeeded, it removes the old ``manifest.json`` and the files that manifest lists
(and nothing else), then moves the new files in, ``manifest.json`` last."""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from drlab.framework.atomic import check_output_dir, staging_dir
from drlab.framework.cli.args import ArgumentParser
from drlab.framework.errors import DrlabInputError


def load_mesh_arg(spec: str):
    """`builtin:face`, a .obj/.ply path or a face-model file (.npz/.pkl, FLAME layout: its
    template) -> (Mesh, pivots in the mesh's coordinates or None)."""
    if spec.startswith("builtin:"):
        what = spec.split(":", 1)[1]
        if what != "face":
            raise DrlabInputError(f"{spec}: unknown built-in mesh (available: builtin:face)")
        from drlab.framework.faces.builtin import builtin_face

        fm = builtin_face()
        pivots = {k: v.detach().cpu().numpy() for k, v in fm.pivots.items()}
        return fm.mesh(), pivots
    from drlab.framework.geometry.mesh import load_mesh

    if Path(spec).suffix.lower() in (".npz", ".pkl", ".pickle"):
        return face_model_arg(spec)
    mesh = load_mesh(spec)
    if mesh.labels is None:
        found = builtin_topology(mesh)
        if found is not None:
            from drlab.framework.faces.model import FACE_STRAY_RADII
            from drlab.framework.geometry.alignment import stray_vertex

            far = stray_vertex(mesh.positions64(), FACE_STRAY_RADII)
            if far is not None:  # it sets the alignment that places the pivots: all wrong
                raise DrlabInputError(
                    f"{spec}: the built-in face's topology, but vertex {far[0] + 1} (counting "
                    f"from 1) lies {far[1]:.3g} median radii from the face's centre: a stray "
                    "vertex; fix or remove it"
                )
            mesh, pivots = found
            print(
                f"{spec}: the built-in face's topology: its labels and pivots are used "
                "(segments pass, hierarchical rig)",
                file=sys.stderr,
            )
            return mesh, pivots
    return mesh, None


def face_model_arg(spec: str):
    """A face-model file (FLAME layout, `faces.flame.load_flame`) as (its template mesh with
    its labels, its pivots), both in the file's own units (the render normalises anyway)."""
    from drlab.framework.faces.flame import load_flame

    fm = load_flame(spec, normalize=False)
    pivots = {k: v.detach().cpu().numpy() for k, v in fm.pivots.items()}
    mesh = fm.mesh()
    if len(fm.label_names) < 2:  # a model without labels: no segments to render
        mesh = replace(mesh, labels=None, label_names=())
    return mesh, pivots


def _near_builtin(mesh) -> str:
    """For a refusal: why a mesh with the built-in face's vertex count did not get its labels
    (`topology_problem`, e.g. flipped winding), or '' for any other mesh."""
    from drlab.framework.faces.builtin import builtin_face
    from drlab.framework.geometry.topology import topology_problem

    fm = builtin_face()
    if mesh.n_vertices != fm.n_vertices:
        return ""
    problem = topology_problem(np.asarray(mesh.faces), fm.faces.cpu().numpy())
    return f" (it has the built-in face's vertex count, but {problem})" if problem else ""


def builtin_topology(mesh):
    """(mesh with the built-in face's labels, pivots (name -> (3,)) in the mesh's coordinates)
    when `mesh` has the built-in face model's topology (its triangles over the same vertices, in
    any face order: what `drlab face sample` writes, or an edit of it that kept the vertex
    order), else None.

    The pivots are measured on the mesh's own vertices, in the model's frame: the mesh is
    brought there by the similarity that best maps the model's template onto it (a head in
    millimetres, turned or moved keeps its own eyes, nose and mouth), then mapped back."""
    from drlab.framework.faces.builtin import builtin_face
    from drlab.framework.faces.model import compute_pivots
    from drlab.framework.geometry.alignment import similarity_transform
    from drlab.framework.geometry.topology import topology_problem

    fm = builtin_face()
    faces = fm.faces.cpu().numpy() if hasattr(fm.faces, "cpu") else np.asarray(fm.faces)
    if mesh.n_vertices != fm.n_vertices or topology_problem(np.asarray(mesh.faces), faces):
        return None  # another mesh (labels are per vertex: any face order or corner is fine)
    import torch

    v = torch.from_numpy(mesh.positions64())  # (N, 3) the file's coordinates, float64
    sim = similarity_transform(fm.template.detach().double(), v)  # model frame -> mesh's
    canonical = sim.apply_inverse_to_vectors(v - sim.translation)  # (N, 3) in the model frame
    labels = fm.labels.cpu().numpy()
    piv = compute_pivots(canonical.numpy(), faces, labels, tuple(fm.label_names))
    pivots = {
        k: sim.apply(torch.from_numpy(np.asarray(p, np.float64))).numpy() for k, p in piv.items()
    }
    return replace(mesh, labels=labels, label_names=tuple(fm.label_names)), pivots


def mesh_source(spec: str) -> str:
    """What manifest.json records as the mesh: `builtin:...` as given, a file as its absolute,
    resolved path (the path as typed is relative to where the render ran, not to the manifest)."""
    return spec if spec.startswith("builtin:") else str(Path(spec).resolve())


def _parse_render_args(argv):
    from drlab.framework.render.settings import PASSES

    p = ArgumentParser(
        prog="drlab render",
        description="Render a mesh through a camera rig: one float32 EXR per view and pass, "
        "sRGB PNG previews and manifest.json (cameras in the input mesh's coordinates).",
    )
    p.add_argument(
        "mesh",
        help="a .obj or .ply file, a face-model file (.npz/.pkl, FLAME layout), or builtin:face",
    )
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
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an earlier render in --out (only the files its manifest.json lists)",
    )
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
    a.old_files = None
    hint = "add --overwrite to replace an earlier render there"
    if check_output_dir(out, "--out", a.overwrite, hint):
        a.old_files = render_files(out)
    return a, passes, out


def render_files(out: Path) -> list:
    """The files of the earlier render in `out`: ``manifest.json`` and every file it lists
    (EXRs and their PNG previews), as plain names inside `out`. `DrlabInputError` when `out`
    holds no readable drlab manifest or the manifest names a path outside `out`."""
    from drlab.framework.lab.files import read_json_strict

    mpath = out / "manifest.json"
    if not mpath.is_file():
        raise DrlabInputError(
            f"--out {out}: --overwrite replaces a drlab render, and {mpath.name} is missing"
        )
    m = read_json_strict(mpath, dict)
    views = m.get("views")
    if not isinstance(views, list) or not all(isinstance(v, dict) for v in views):
        raise DrlabInputError(f"{mpath}: not a drlab render manifest (no list of views)")
    names = []
    for v in views:
        files = v.get("files") if isinstance(v.get("files"), dict) else {}
        previews = v.get("previews") if isinstance(v.get("previews"), dict) else {}
        for f in list(files.values()) + list(previews.values()):
            names.append(f)
            if isinstance(f, str) and f.endswith(".exr"):
                names.append(f[: -len(".exr")] + ".png")  # previews of manifests without them
    out_names = []
    for f in names:
        if not isinstance(f, str) or not f or Path(f).name != f or f in (".", ".."):
            raise DrlabInputError(f"{mpath}: lists {f!r}, which is not a file name inside {out}")
        if (out / f).is_dir():
            raise DrlabInputError(f"{mpath}: lists {f!r}, which is a directory")
        if f not in out_names:
            out_names.append(f)
    return out_names + ["manifest.json"]


def studio_lights(norm) -> list:
    """One key light (front, right, above) placed in the mesh's normalised frame and mapped to
    input coordinates; its intensity scales with the squared distance so a surface facing it
    has a radiance of about 0.4 for albedo 0.5. (One light: with several, each sample picks one
    at random and the image gets noisy at low spp.) The positions are those for the front
    camera; `render_to_dir` turns the light with each camera (`lights_follow_cameras`), so an
    orbit's views from behind are lit as the front one is."""
    from drlab.framework.render.settings import PointLight

    s2 = 1.0 / float(norm.scale) ** 2
    lights = []
    for pos, power in (((1.2, 1.5, 3.0), 30.0),):
        p = norm.invert(np.asarray(pos, np.float64)[None])[0]
        lights.append(PointLight(tuple(float(x) for x in p), (power * s2,) * 3))
    return lights


def render_to_dir(
    mesh,
    pivots,
    mesh_spec: str,
    rig: str,
    passes,
    res: int,
    spp: int,
    sppp: int,
    out: Path,
    old_files: Optional[Sequence[str]] = None,
    source: Optional[str] = None,
) -> dict:
    """Render `mesh` through a rig and write EXRs, PNG previews and manifest.json into `out`.

    The rig is placed in the mesh's normalised frame and mapped back, so cameras and depth are
    in the input mesh's coordinates. Files are written to a temporary folder first and moved
    into `out` only when everything succeeded. `old_files` (from `render_files`): the earlier
    render's files, removed (manifest.json first) just before the new files move in. `mesh_spec`
    names the mesh in messages; `source` is what manifest.json records (default `mesh_spec`;
    `cmd_render` passes `mesh_source(spec)`).

    The normalisation comes from the vertices the faces use (unreferenced ones would move the
    framing) in float64 (`Mesh.positions64`: a small mesh far from the origin keeps its shape);
    the vertices are rounded to float32 only in the normalised frame.
    """
    from drlab.framework.geometry.mesh import Normalization, check_radius, normalization_for

    v64 = mesh.positions64()
    try:
        norm = normalization_for(v64, mesh.faces)
    except DrlabInputError as exc:
        raise DrlabInputError(f"{mesh_spec}: {exc}") from None
    check_radius(mesh_spec, 1.0 / norm.scale)
    import torch

    from drlab.framework.imaging.files import write_exr, write_png_preview
    from drlab.framework.render.mesh_renderer import MeshRenderer
    from drlab.framework.render.rigs import parse_rig
    from drlab.framework.render.settings import RenderSettings

    pivots_n = (
        None
        if pivots is None
        else {k: norm.apply(np.asarray(v, np.float64)[None])[0] for k, v in pivots.items()}
    )
    if rig == "hierarchical" and pivots is None:
        print(
            f"{mesh_spec}: no face pivots (neither the built-in face's topology nor a face-model "
            "file): the part views aim where the built-in face's eyes, nose and mouth lie in "
            "the unit sphere",
            file=sys.stderr,
        )
    try:
        cams_n = list(parse_rig(rig, res, pivots_n))
    except ValueError as exc:
        raise DrlabInputError(f"--rig: {exc}") from None
    cams = [c.unnormalized(norm) for c in cams_n]  # what the manifest reports
    if "segments" in passes and (mesh.labels is None or not mesh.label_names):
        raise DrlabInputError(
            f"{mesh_spec}: the segments pass needs per-vertex labels, and this mesh has none"
            + _near_builtin(mesh)
        )
    # rendered in the normalised frame (unit sphere) whatever the mesh's units, so clip planes
    # and intersection epsilons (absolute numbers) fit every scale; images are invariant under
    # the similarity, except depth, which is mapped back to the input units below
    v_n = norm.apply(v64)
    # unreferenced vertices are not drawn, yet far ones could leave float32's range in this
    # frame (and widen the renderer's bounds): park them at the centre; indices stay as they are
    unused = np.ones(mesh.n_vertices, bool)
    unused[np.asarray(mesh.faces).reshape(-1)] = False
    v_n[unused] = 0.0
    renderer = MeshRenderer(
        mesh.faces,
        mesh.n_vertices,
        cams_n,
        passes,
        labels=mesh.labels,
        label_names=mesh.label_names,
        uvs=mesh.uvs,
        lights=studio_lights(Normalization.identity()),
        lights_follow_cameras=True,  # about the mesh's centre, the normalised frame's origin
        settings=RenderSettings(spp=spp, sppp=sppp),
    )
    with torch.no_grad():
        images = renderer.render(torch.as_tensor(v_n, dtype=torch.float32))
    images = [
        {k: (img / float(norm.scale) if k == "depth" else img) for k, img in view.items()}
        for view in images
    ]
    try:
        tmp = staging_dir(out)
    except OSError as exc:
        raise DrlabInputError(f"--out {out}: cannot write there ({exc.strerror})") from None
    try:
        views = []
        for cam, imgs in zip(cams, images):
            files, previews = {}, {}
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
                previews[pname] = f"{cam.name}_{pname}.png"
            views.append(
                {**cam.as_dict(), "files": files, "previews": previews, "level": cam.level}
            )
        manifest = {
            "mesh": mesh_spec if source is None else source,
            "normalization": norm.as_dict(),
            "rig": rig,
            "passes": list(passes),
            "spp": spp,
            "label_names": list(mesh.label_names) if mesh.labels is not None else [],
            "views": views,
        }
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2))
        old = set(old_files or ())
        clash = sorted(
            f.name for f in tmp.iterdir() if (out / f.name).exists() and f.name not in old
        )
        if clash:  # a file of the user's that the earlier manifest does not list: keep it
            raise DrlabInputError(
                f"--out {out}: {clash[0]} exists and is not part of the earlier render; "
                "nothing was changed"
            )
        out.mkdir(parents=True, exist_ok=True)
        if old_files:  # the earlier render: its manifest first, then the files it listed
            for name in ["manifest.json"] + [n for n in old_files if n != "manifest.json"]:
                try:
                    (out / name).unlink()
                except FileNotFoundError:
                    pass
        for f in sorted(tmp.iterdir(), key=lambda f: f.name == "manifest.json"):
            os.replace(f, out / f.name)  # same filesystem (tmp is a sibling); manifest last
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return manifest


def cmd_render(argv: Sequence[str]) -> int:
    a, passes, out = _parse_render_args(argv)
    mesh, pivots = load_mesh_arg(a.mesh)
    t = time.perf_counter()
    manifest = render_to_dir(
        mesh,
        pivots,
        a.mesh,
        a.rig,
        passes,
        a.res,
        a.spp,
        a.sppp,
        out,
        old_files=a.old_files,
        source=mesh_source(a.mesh),
    )
    print(
        f"wrote {len(manifest['views'])} views x {len(passes)} passes to {out} "
        f"({time.perf_counter() - t:.1f} s); manifest: {out / 'manifest.json'}"
    )
    return 0
