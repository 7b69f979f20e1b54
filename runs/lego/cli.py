"""``drlab lego apply RUN_DIR MESH [MESH ...] --out DIR [--style NAME]``: stylise a user's
meshes with the D_T of a finished `drlab run lego` run. (``drlab lego prefer --out F.json``:
whether the sampled-code losses prefer each identity's ground truth over displacement transfer,
and whether their gradients lead there, `diagnostics.py`.)

Each MESH (.obj / .ply in the built-in face model's topology, e.g. from ``drlab face sample``)
gets its code z fitted through the run's D_S (`deformation.fit_code`), and ``DIR/<stem>.obj`` is
written with the input's vertex count and order: V + D_T(z) - D_S(z), i.e. the style that D_T
adds on top of D_S, added to the input's own vertices (D_S's reconstruction error stays out of
the result). A mesh that is a face of the model as it is (`drlab face sample`'s, to float
rounding) is used as it is, so that apply writes what the held-out evaluation measures; any
other mesh (other units, turned or moved by any amount, or sculpted) is brought into the
model's frame by a similarity (`styles.to_model_frame`), and the style's displacement is mapped
back into the mesh's own frame. That result depends on the mesh's shape only: the same mesh
turned, scaled or moved gets the same style turned, scaled and moved (to float32 rounding).
The alignment's scale is ambiguous with the model's shape codes (they express a uniform
scale), so a face of the model turned or moved gets a style ~10 % of the style's error apart
from the untouched face's (measured on a no_nose run: 2.12 % against 1.91 % of the style's
size). The input's vertices are kept in float64 and written with the digits that read back
the same numbers. ``DIR/apply.json`` lists, per
mesh, the fit error |D_S(z) - V| in model units (a large one means the mesh is far from what
the face model can express), the mean displacement added (``mean_added_displacement`` in model
units, ``mean_added_in_file_units`` in the input's) and the alignment used (null when none was
needed).

A run of ``--style zoo`` holds one D_T per style (``dt/NAME.pt``): pick one with ``--style``.
Bad input (missing run dir or D_T, a run of another face model, a bad or foreign-topology mesh,
two inputs with the same stem, a non-empty DIR): one line, exit 2, nothing written; every input
is checked before anything is computed. A mesh's faces may be the model's triangles in another
order or starting at another corner (the output keeps them as they were); another vertex or
triangle count, flipped winding or other triangles are refused, saying which. A D_T that adds
nothing (an exemplar pair of equal meshes) or moves the whole head warns once.
"""

from __future__ import annotations

import math
import shutil
import warnings
from pathlib import Path
from typing import Sequence

from drlab.framework.atomic import check_output_dir, staging_dir
from drlab.framework.cli.args import ArgumentParser
from drlab.framework.errors import DrlabInputError


def _parse(argv):
    p = ArgumentParser(prog="drlab lego", description="LeGO utilities.")
    sub = p.add_subparsers(dest="action")
    s = sub.add_parser(
        "apply",
        help="stylise meshes with a run's D_T",
        description="Stylise meshes (the built-in face model's topology) with a run's D_T.",
    )
    s.add_argument("run_dir", help="directory of a finished `drlab run lego` run")
    s.add_argument("meshes", nargs="+", help=".obj / .ply files in the face model's topology")
    s.add_argument("--out", required=True, help="output folder (new or empty)")
    s.add_argument("--style", default="", help="which D_T of a `--style zoo` run")
    s.add_argument("--fit-steps", type=int, default=100, help="Adam steps of the code fit")
    q = sub.add_parser(
        "prefer",
        help="do the sampled-code losses prefer the ground truth over displacement transfer?",
        description="Per style and loss (L_across, L_in, L_style, L_geo): the fraction of "
        "held-out identities whose ground-truth stylisation scores lower than displacement "
        "transfer's, and where the loss's gradient at transfer's result points (cosine with "
        "GT - TR, mean vertex distance to GT after the best step; runs/lego/diagnostics.py).",
    )
    q.add_argument("--styles", default="zoo", help="comma-separated style names, or zoo")
    q.add_argument("--identities", type=int, default=8, help="held-out identities per style")
    q.add_argument("--seed", type=int, default=2026, help="seed of the identities")
    q.add_argument("--res", type=int, default=64, help="pixels per view")
    q.add_argument(
        "--support-mask",
        type=float,
        default=0.0,
        help="weight each gradient by the exemplar's support first (the run's support_mask)",
    )
    q.add_argument("--out", required=True, help="JSON file to write (new)")
    a = p.parse_args(list(argv))
    if a.action == "prefer":
        return _check_prefer(a)
    if a.action != "apply":
        raise DrlabInputError(
            "usage: drlab lego apply RUN_DIR MESH [MESH ...] --out DIR | drlab lego prefer "
            "--out FILE.json"
        )
    if a.fit_steps < 0:
        raise DrlabInputError(f"--fit-steps {a.fit_steps}: must be >= 0")
    return a


def _check_prefer(a):
    from drlab.framework.atomic import check_writable_dir
    from drlab.runs.lego.styles import STYLES, ZOO

    names = list(ZOO) if a.styles == "zoo" else [s.strip() for s in a.styles.split(",")]
    bad = [n for n in names if n not in STYLES]
    if bad or not names:
        raise DrlabInputError(
            f"--styles: unknown style {bad[0] if bad else '(none)'}; styles: {', '.join(STYLES)}"
        )
    a.styles = names
    if a.identities < 1:
        raise DrlabInputError(f"--identities {a.identities}: must be >= 1")
    if not (a.support_mask >= 0 and math.isfinite(a.support_mask)):
        raise DrlabInputError(f"--support-mask {a.support_mask}: must be finite and >= 0")
    if not 16 <= a.res <= 1024:
        raise DrlabInputError(f"--res {a.res}: must be between 16 and 1024")
    out = Path(a.out)
    if out.exists():
        raise DrlabInputError(f"--out {out}: exists")
    check_writable_dir(out.parent if str(out.parent) else Path("."), "--out")
    return a


def cmd_prefer(a) -> int:
    """`drlab lego prefer`: the loss-preference table (stdout) and JSON (--out)."""
    from drlab.framework.lab.files import write_json
    from drlab.runs.lego.diagnostics import preference_table, run_preference

    res = run_preference(
        a.styles,
        a.identities,
        a.seed,
        res=a.res,
        progress=lambda m: print(f"[lego prefer] {m}"),
        support_mask=a.support_mask,
    )
    meta = {"identities": a.identities, "seed": a.seed, "support_mask": a.support_mask}
    write_json(Path(a.out), {**meta, "styles": res})
    print(preference_table(res), end="")
    return 0


def find_dt(run_dir: Path, style: str = "") -> Path:
    """The D_T file of a run: RUN_DIR/dt.pt, or RUN_DIR/dt/STYLE.pt of a zoo run."""
    if not run_dir.is_dir():
        raise DrlabInputError(f"{run_dir}: no such run directory")
    if style:
        p = run_dir / "dt" / f"{style}.pt"
        if p.is_file():
            return p
        if (run_dir / "dt.pt").is_file():
            blob_style = _peek_style(run_dir / "dt.pt")
            if blob_style == style:
                return run_dir / "dt.pt"
        raise DrlabInputError(f"{run_dir}: no D_T of style {style!r} ({_available(run_dir)})")
    if (run_dir / "dt.pt").is_file():
        return run_dir / "dt.pt"
    zoo = sorted((run_dir / "dt").glob("*.pt")) if (run_dir / "dt").is_dir() else []
    if len(zoo) == 1:
        return zoo[0]
    if zoo:
        raise DrlabInputError(
            f"{run_dir}: a zoo run with {len(zoo)} D_T; pick one with --style "
            f"({_available(run_dir)})"
        )
    raise DrlabInputError(f"{run_dir}: no dt.pt (not a finished `drlab run lego` run)")


def _available(run_dir: Path) -> str:
    """The styles of a run's D_T files, for messages: a zoo run's dt/*.pt, a one-style run's
    dt.pt (its style read from the file)."""
    names = (
        [p.stem for p in sorted((run_dir / "dt").glob("*.pt"))] if (run_dir / "dt").is_dir() else []
    )
    if not names and (run_dir / "dt.pt").is_file():
        names = [_peek_style(run_dir / "dt.pt") or "dt.pt, style unknown"]
    return "styles: " + (", ".join(names) if names else "none")


def _peek_style(path: Path) -> str:
    import torch

    try:
        return str(torch.load(path, map_location="cpu", weights_only=True).get("style", ""))
    except Exception:
        return ""


def load_networks(path: Path, fm):
    """(D_S, D_T) of a saved run file; a `DrlabInputError` for an unreadable file or another
    face model."""
    import torch

    from drlab.runs.lego.deformation import DeformConfig, face_model_digest, make_network

    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
        dcfg = DeformConfig(**blob["net"])
    except Exception as exc:
        raise DrlabInputError(f"{path}: unreadable D_T file ({type(exc).__name__})") from None
    if blob.get("face_model_digest") != face_model_digest(fm):
        raise DrlabInputError(
            f"{path}: trained on another face model than the built-in one (or under other CPU "
            "numerics: a script that imported torch or numpy before drlab builds the model's "
            "arrays with other last bits; import drlab first)"
        )
    nets = []
    for key in ("ds", "dt"):
        net = make_network(fm, dcfg)
        try:
            net.load_state_dict(blob[key])
        except Exception as exc:
            raise DrlabInputError(f"{path}: bad {key} state ({type(exc).__name__})") from None
        for p in net.parameters():
            p.requires_grad_(False)
        nets.append(net)
    return nets[0], nets[1]


# A fitted code whose D_S mesh is further than this (mean vertex distance, model units; the
# built-in face is ~1 unit across, its median edge 0.037) from the input does not describe it:
# the model's own faces fit to ~0.0002 with the full D_S and ~0.01 with a quick run's, while a
# mirrored or flattened face or one with an outlier vertex fit to 0.15-0.28
FIT_WARN = 0.05
# the style a D_T adds (mean vertex distance, model units) below which it adds nothing (an
# exemplar pair of two equal meshes trains D_T = D_S: 0 to ~1e-6), and above which (a fraction of
# the mean face's RMS radius, ~0.6) it is more a move of the whole head than a style (a stylised
# exemplar translated or turned as a whole in the sculpting tool)
STYLE_EMPTY = 1e-5
STYLE_WHOLE_HEAD = 0.25


def style_warning(added: float, radius: float):
    """A warning (str) about a D_T's added displacement `added` (model units) on a face of RMS
    radius `radius` (model units), or None when it looks like a style."""
    if added < STYLE_EMPTY:
        return (
            f"the run's D_T adds nothing (mean {added:.2g}): were its exemplar meshes "
            "identical? the outputs equal the inputs"
        )
    if added > STYLE_WHOLE_HEAD * radius:
        return (
            f"the run's style moves every vertex by {added:.3g} on average ({added / radius:.0%} "
            "of the face's radius): was the stylised exemplar moved or turned as a whole?"
        )
    return None


def apply_style(ds, dt, fm, vertices, fit_steps: int = 100):
    """(stylised vertices (N,3) in the input's frame, fit error, mean added displacement, the
    alignment used or None) for one mesh (N,3) in the face model's topology. The code is fitted
    in the model's frame (a mesh outside it is aligned first, `styles.to_model_frame`); the
    style's displacement D_T(z) - D_S(z) is mapped back into the input's frame and added to the
    input's own vertices. Fit error and displacement are mean vertex distances in model units."""
    import torch

    from drlab.runs.lego.deformation import fit_code
    from drlab.runs.lego.styles import to_model_frame

    v_model, sim = to_model_frame(vertices, fm)
    v_model = v_model.float()  # the networks' precision, in the model's frame
    zs, ze = fit_code(ds, fm, v_model, steps=fit_steps)
    with torch.no_grad():
        s = ds(fm.template, zs, ze)[0]
        d = dt(fm.template, zs, ze)[0] - s
        fit = float((s - v_model).norm(dim=-1).mean())
    added = float(d.norm(dim=-1).mean())
    d = d.double() if sim is None else sim.apply_inverse_to_vectors(d.double())
    # added in float64 to the input's own (float64) vertices: a face far from the origin keeps
    # the bits of every vertex the style leaves alone
    return vertices.double() + d, fit, added, sim


def _model_radius(fm) -> float:
    """RMS distance (model units) of the mean face's vertices from their centroid."""
    t = fm.template.double()
    return float(((t - t.mean(0)) ** 2).sum(-1).mean().sqrt())


def cmd_lego(argv: Sequence[str]) -> int:
    a = _parse(argv)
    if a.action == "prefer":
        return cmd_prefer(a)
    from drlab.framework.faces.builtin import builtin_face
    from drlab.framework.geometry.mesh import Mesh, save_mesh
    from drlab.framework.lab.files import write_json
    from drlab.runs.lego.styles import load_template_mesh

    run_dir, out = Path(a.run_dir), Path(a.out)
    dt_path = find_dt(run_dir, a.style)
    check_output_dir(out)
    stems = [Path(m).stem for m in a.meshes]
    dup = sorted({s for s in stems if stems.count(s) > 1})
    if dup:
        raise DrlabInputError(f"two inputs would both write {dup[0]}.obj")
    fm = builtin_face()
    # all checked before any work; each result is written with its input's own faces
    meshes = [load_template_mesh(m, fm, with_faces=True) for m in a.meshes]
    ds, dt = load_networks(dt_path, fm)
    tmp = staging_dir(out)
    report = []
    try:
        for src, stem, (V, faces) in zip(a.meshes, stems, meshes):
            res, fit, added, sim = apply_style(ds, dt, fm, V, a.fit_steps)
            v64 = res.numpy()
            in_file = float((res - V.double()).norm(dim=-1).mean())  # the input's units
            save_mesh(tmp / f"{stem}.obj", Mesh(v64, faces, name=stem, source_vertices=v64))
            report.append(
                {
                    "input": str(src),
                    "output": f"{stem}.obj",
                    "fit_error": fit,
                    "mean_added_displacement": added,
                    "mean_added_in_file_units": in_file,
                    "alignment": None if sim is None else sim.as_dict(),
                }
            )
            note = style_warning(added, _model_radius(fm))
            if note and not report[:-1]:  # the same D_T for every mesh: once
                warnings.warn(f"{dt_path}: {note}", stacklevel=1)
            if fit > FIT_WARN:
                warnings.warn(
                    f"{src}: fit error {fit:.3f} (> {FIT_WARN}): the face model's codes do not "
                    "express this mesh (mirrored, flattened, an outlier vertex?); the style was "
                    "added to it anyway, check the result",
                    stacklevel=1,
                )
            moved = "" if sim is None else f", aligned to the model's frame (scale {sim.scale:.4g})"
            units = "" if sim is None else f" model units, {in_file:.4g} in the file's"
            print(
                f"{src} -> {out / (stem + '.obj')} (fit error {fit:.5f}, added {added:.5f}"
                f"{units}{moved})"
            )
        write_json(tmp / "apply.json", {"run": str(run_dir), "dt": str(dt_path), "meshes": report})
        out.mkdir(parents=True, exist_ok=True)
        for f in sorted(tmp.iterdir()):
            shutil.move(str(f), out / f.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


def main(argv=None) -> int:  # python -m drlab.runs.lego.cli apply ...
    import sys

    from drlab.framework.cli.main import main as drlab_main

    return drlab_main(["lego", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    raise SystemExit(main())
