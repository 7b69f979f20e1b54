"""``drlab face sample --n N --seed S [--expressions K] --out DIR``: identities of the built-in
face model as OBJ files in its topology (the topology `drlab lego apply` and LeGO's user
exemplars need), so a user can sculpt an exemplar pair in any tool.

Writes ``DIR/face_000.obj`` ... (neutral), with ``--expressions K`` also
``DIR/face_000_expr_00.obj`` ... (K random expressions per identity), and ``DIR/codes.json``
(the identity and expression codes, the model, the vertex and face counts). Codes: identity
beta ~ N(0, scale^2) from ``--seed``; expressions psi ~ N(0, 0.5^2) with jaw_open / eye_close
one-sided. Bad input (N < 1, K < 0, more than 10000 meshes N x (1 + K) in all, a DIR that
is a file or not empty): one line, exit 2, nothing written. Files go to a temporary folder
beside DIR and are moved in when all are written.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Sequence

from drlab.framework.atomic import check_output_dir, staging_dir
from drlab.framework.cli.args import ArgumentParser
from drlab.framework.errors import DrlabInputError

#: the 64-bit signed seeds: torch.Generator.manual_seed takes a negative one modulo 2^64 (as it
#: has always been here), so -1 and 2^64 - 1 would name the same faces; within this range every
#: seed names its own (torch raises an overflow error past 2^64 - 1)
SEED_RANGE = (-(2**63), 2**63 - 1)
SCALE_MAX = 100.0  # the bound --scale has always had; the message now states it
#: meshes one call writes, N x (1 + K): each OBJ of the built-in face is ~0.3 MB, so the
#: bounds of --n and --expressions alone (10000 x 101 files) would be ~300 GB
MAX_MESHES = 10000


def _parse(argv):
    p = ArgumentParser(prog="drlab face", description="Built-in face model utilities.")
    sub = p.add_subparsers(dest="action")
    s = sub.add_parser(
        "sample",
        help="write N identities of the built-in face model as OBJ",
        description="Write N identities of the built-in face model as OBJ (its topology).",
    )
    s.add_argument("--n", type=int, required=True, help="number of identities (1-10000)")
    s.add_argument("--seed", type=int, default=0, help="seed of the identity codes")
    s.add_argument(
        "--expressions", type=int, default=0, help="random expressions per identity (0-100)"
    )
    s.add_argument(
        "--scale",
        type=float,
        default=1.0,
        help=f"identity codes ~ N(0, scale^2), 0 < scale < {SCALE_MAX:g}",
    )
    s.add_argument("--out", required=True, help="output folder (new or empty)")
    a = p.parse_args(list(argv))
    if a.action != "sample":
        raise DrlabInputError("usage: drlab face sample --n N --seed S [--expressions K] --out DIR")
    if not 1 <= a.n <= 10000:
        raise DrlabInputError(f"--n {a.n}: must be 1..10000")
    if not 0 <= a.expressions <= 100:
        raise DrlabInputError(f"--expressions {a.expressions}: must be 0..100")
    total = a.n * (1 + a.expressions)
    if total > MAX_MESHES:
        raise DrlabInputError(
            f"--n {a.n} --expressions {a.expressions}: {total} meshes (N x (1 + K)), at most "
            f"{MAX_MESHES} a call"
        )
    if not SEED_RANGE[0] <= a.seed <= SEED_RANGE[1]:
        raise DrlabInputError(
            f"--seed {a.seed}: must be between {SEED_RANGE[0]} and {SEED_RANGE[1]} (a 64-bit seed)"
        )
    if not (a.scale > 0 and a.scale < SCALE_MAX):  # (nan fails both)
        raise DrlabInputError(f"--scale {a.scale}: must be > 0 and < {SCALE_MAX:g}")
    out = Path(a.out)
    check_output_dir(out)
    return a, out


def sample_faces(n: int, seed: int, expressions: int, scale: float, out: Path) -> dict:
    """Write the OBJ files and codes.json into `out` (through a temporary folder)."""
    import torch

    from drlab.framework.faces.builtin import builtin_face
    from drlab.framework.geometry.mesh import save_mesh
    from drlab.framework.lab.files import write_json

    fm = builtin_face()
    g = torch.Generator().manual_seed(int(seed))
    beta = torch.randn(n, fm.n_shape, generator=g) * scale
    psi = None
    if expressions:
        _, psi = fm.sample_codes(n * expressions, generator=g, expr_scale=0.5)
        psi = psi.reshape(n, expressions, fm.n_expr)
    tmp = staging_dir(out)
    files = []
    try:
        for i in range(n):
            name = f"face_{i:03d}.obj"
            save_mesh(tmp / name, fm.mesh(beta[i]))
            files.append({"file": name, "identity": i, "expression": None})
            for k in range(expressions):
                name = f"face_{i:03d}_expr_{k:02d}.obj"
                save_mesh(tmp / name, fm.mesh(beta[i], psi[i, k]))
                files.append({"file": name, "identity": i, "expression": k})
        write_json(
            tmp / "codes.json",
            {
                "model": fm.name,
                "n_vertices": fm.n_vertices,
                "n_faces": int(fm.faces.shape[0]),
                "seed": int(seed),
                "scale": float(scale),
                "shape_names": list(fm.shape_names),
                "expression_names": list(fm.expression_names),
                "identities": beta.tolist(),
                "expressions": None if psi is None else psi.tolist(),
                "files": files,
            },
        )
        out.mkdir(parents=True, exist_ok=True)
        for f in sorted(tmp.iterdir()):
            shutil.move(str(f), out / f.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"files": len(files), "out": str(out)}


def cmd_face(argv: Sequence[str]) -> int:
    a, out = _parse(argv)
    res = sample_faces(a.n, a.seed, a.expressions, a.scale, out)
    print(f"wrote {res['files']} meshes of the built-in face model to {out} (codes.json)")
    return 0
