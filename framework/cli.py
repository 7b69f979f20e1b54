"""The `drlab` command line.

    drlab doctor
    drlab render MESH --rig front|orbit:N|hierarchical --passes normals,mask --res 64 --spp 4 --out DIR
    drlab bench NAME --json FILE [...]
    drlab run EXPERIMENT [...] --out DIR      drlab sweep SPEC.yaml --out DIR
    drlab report DIR                          drlab demo [--out DIR]

Bad input (a missing file, an unknown pass, a wrong config key...) prints ONE line on stderr and
exits with code 2, writing nothing.
"""
from __future__ import annotations

import argparse
import importlib
import json
import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from typing import Optional, Sequence

from .errors import DrlabInputError


class ArgumentParser(argparse.ArgumentParser):
    """argparse that raises `error_class` (a DrlabInputError) instead of printing the usage and
    exiting, so a bad command line is one line on stderr and exit code 2."""

    def __init__(self, *args, error_class=DrlabInputError, prefix_errors: bool = True, **kw):
        super().__init__(*args, **kw)
        self._error_class, self._prefix = error_class, prefix_errors

    def error(self, message):
        raise self._error_class(f"{self.prog}: {message}" if self._prefix else message)


_Parser = ArgumentParser


def _fail(msg: str) -> int:
    print(f"drlab: error: {msg}", file=sys.stderr)
    return 2


# --------------------------------------------------------------------------- doctor
def cmd_doctor(argv: Sequence[str]) -> int:
    """Print the backend set-up and render a tiny image; exit 0 when rendering works."""
    _Parser(prog="drlab doctor").parse_args(argv)
    from . import backend
    info = backend.init()
    import drjit as dr
    import mitsuba as mi
    import numpy as np
    import torch
    print(f"variant        {info.variant}")
    print(f"libLLVM        {info.llvm_path or '-'} (version {info.llvm_version or '-'})")
    print(f"mitsuba        {mi.__version__}")
    print(f"drjit          {dr.__version__}")
    print(f"torch          {torch.__version__}")
    print(f"threads        {info.threads} (Dr.Jit and torch)")
    print(f"gpu            {info.gpu or 'none'}")
    t = time.perf_counter()
    from .bridge import MeshRenderer
    from .cameras import front_rig
    import trimesh
    sphere = trimesh.creation.icosphere(2, radius=0.5)
    r = MeshRenderer(np.asarray(sphere.faces), len(sphere.vertices), front_rig(16), ["mask", "normals"])
    out = r.render(torch.tensor(np.asarray(sphere.vertices), dtype=torch.float32))[0]
    cover = float(out["mask"].mean())
    expected = np.pi * 0.5 ** 2 / (2 * 2.5 * np.tan(np.radians(22.5))) ** 2
    ok = abs(cover - expected) < 0.1
    print(f"render         16x16 sphere, coverage {cover:.3f} (expected ~{expected:.3f}), "
          f"{time.perf_counter() - t:.2f} s: {'ok' if ok else 'WRONG'}")
    return 0 if ok else 1


# --------------------------------------------------------------------------- render
def load_mesh_arg(spec: str):
    """`builtin:face` or a .obj/.ply path -> (Mesh, pivots in the mesh's coordinates or None)."""
    if spec.startswith("builtin:"):
        what = spec.split(":", 1)[1]
        if what != "face":
            raise DrlabInputError(f"{spec}: unknown built-in mesh (available: builtin:face)")
        from .face_model import builtin_face
        fm = builtin_face()
        pivots = {k: v.detach().cpu().numpy() for k, v in fm.pivots.items()}
        return fm.mesh(), pivots
    from .mesh import load_mesh
    return load_mesh(spec), None


def _parse_render_args(argv):
    p = _Parser(prog="drlab render")
    p.add_argument("mesh")
    p.add_argument("--rig", default="front")
    p.add_argument("--passes", default="normals,mask")
    p.add_argument("--res", type=int, default=128)
    p.add_argument("--spp", type=int, default=4)
    p.add_argument("--sppp", type=int, default=1)
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    from .bridge import PASSES
    passes = [s.strip() for s in a.passes.split(",") if s.strip()]
    bad = [s for s in passes if s not in PASSES]
    if bad or not passes:
        raise DrlabInputError(f"--passes: unknown pass {', '.join(bad) or '(none)'}; available: {', '.join(PASSES)}")
    if not 4 <= a.res <= 4096:
        raise DrlabInputError(f"--res {a.res}: must be between 4 and 4096")
    if not 1 <= a.spp <= 4096:
        raise DrlabInputError(f"--spp {a.spp}: must be between 1 and 4096")
    out = Path(a.out)
    if out.exists() and not out.is_dir():
        raise DrlabInputError(f"--out {out}: exists and is not a directory")
    return a, passes, out


def studio_lights(norm) -> list:
    """One key light (front, right, above) placed in the mesh's normalised frame and mapped to
    input coordinates; its intensity scales with the squared distance so a surface facing it
    has a radiance of about 0.4 for albedo 0.5. (One light: with several, each sample picks one
    at random and the image gets noisy at low spp.)"""
    from .bridge import PointLight
    s2 = 1.0 / float(norm.scale) ** 2
    lights = []
    for pos, power in (((1.2, 1.5, 3.0), 30.0),):
        p = norm.invert(np.asarray(pos, np.float64)[None])[0]
        lights.append(PointLight(tuple(float(x) for x in p), (power * s2,) * 3))
    return lights


def render_to_dir(mesh, pivots, mesh_spec: str, rig: str, passes, res: int, spp: int, sppp: int, out: Path) -> dict:
    """Render `mesh` through a rig and write EXRs, PNG previews and manifest.json into `out`.

    The rig is placed in the mesh's normalised frame and mapped back, so cameras and depth are
    in the input mesh's coordinates. Files are written to a temporary folder first and moved
    into `out` only when everything succeeded.
    """
    import numpy as np
    import torch
    from .bridge import MeshRenderer, RenderSettings
    from .cameras import parse_rig
    from .imageio import write_exr, write_png_preview
    from .mesh import normalization_for

    norm = normalization_for(mesh.vertices)
    pivots_n = None if pivots is None else {k: norm.apply(np.asarray(v, np.float64)[None])[0] for k, v in pivots.items()}
    try:
        cams = [c.unnormalized(norm) for c in parse_rig(rig, res, pivots_n)]
    except ValueError as exc:
        raise DrlabInputError(f"--rig: {exc}") from None
    if "segments" in passes and (mesh.labels is None or not mesh.label_names):
        raise DrlabInputError(f"{mesh_spec}: the segments pass needs per-vertex labels, and this mesh has none")
    renderer = MeshRenderer(mesh.faces, mesh.n_vertices, cams, passes, labels=mesh.labels,
                            label_names=mesh.label_names, uvs=mesh.uvs, lights=studio_lights(norm),
                            settings=RenderSettings(spp=spp, sppp=sppp))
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
                write_png_preview(tmp / f"{cam.name}_{pname}.png", img, pname if pname in ("normals", "depth", "segments") else "linear")
                files[pname] = fname
            views.append({**cam.as_dict(), "files": files, "level": cam.level})
        manifest = {"mesh": mesh_spec, "normalization": norm.as_dict(), "rig": rig, "passes": list(passes),
                    "spp": spp, "label_names": list(mesh.label_names) if mesh.labels is not None else [],
                    "views": views}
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
    print(f"wrote {len(manifest['views'])} views x {len(passes)} passes to {out} "
          f"({time.perf_counter() - t:.1f} s); manifest: {out / 'manifest.json'}")
    return 0


# --------------------------------------------------------------------------- bench
def cmd_bench(argv: Sequence[str]) -> int:
    p = _Parser(prog="drlab bench", add_help=True)
    p.add_argument("name")
    p.add_argument("--json", required=True, dest="json_path")
    a, rest = p.parse_known_args(argv)
    if not a.name.isidentifier():
        raise DrlabInputError(f"unknown benchmark {a.name!r}")
    try:
        mod = importlib.import_module(f"framework.bench.{a.name}")
    except ModuleNotFoundError as exc:
        if exc.name == f"framework.bench.{a.name}":
            import pkgutil
            from . import bench
            names = sorted(m.name for m in pkgutil.iter_modules(bench.__path__))
            raise DrlabInputError(f"unknown benchmark {a.name!r} (available: {', '.join(names)})") from None
        raise
    result = mod.run(list(rest))
    path = Path(a.json_path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2))
    print(f"wrote {path}")
    return 0


def _delegate(module: str, func: str):
    def run(argv):
        mod = importlib.import_module(f"framework.{module}")
        return int(getattr(mod, func)(list(argv)) or 0)
    return run


COMMANDS = {
    "doctor": cmd_doctor,
    "render": cmd_render,
    "bench": cmd_bench,
    "run": _delegate("runner", "cli_run"),
    "sweep": _delegate("sweep", "cli_sweep"),
    "report": _delegate("report", "cli_report"),
    "demo": _delegate("demo", "cli_demo"),
}


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if hasattr(signal, "SIGPIPE"):  # `drlab doctor | head` ends quietly, like other CLI tools
        signal.signal(signal.SIGPIPE, signal.SIG_DFL)
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        return 0 if argv else 2
    cmd, rest = argv[0], argv[1:]
    if cmd not in COMMANDS:
        return _fail(f"unknown command {cmd!r} (commands: {', '.join(COMMANDS)})")
    try:
        return COMMANDS[cmd](rest)
    except DrlabInputError as exc:
        return _fail(str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
