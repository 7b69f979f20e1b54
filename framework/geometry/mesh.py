"""Triangle meshes: one `Mesh` type, OBJ/PLY loading with validation, unit-sphere normalisation.

    from drlab.framework.geometry.mesh import load_mesh, normalize_unit_sphere
    mesh = load_mesh("head.obj")                 # raises framework.errors.MeshError on bad input
    unit, norm = normalize_unit_sphere(mesh)      # unit.vertices == norm.apply(mesh.vertices)
    back = norm.invert(unit.vertices)             # input coordinates again

Every validation error is a `MeshError` whose message is ONE line naming the file and the
problem (the CLI prints it and exits with code 2). Degenerate (zero-area) faces only warn,
unless no face has area. Coordinates are read and checked in float64; `Mesh.vertices` holds
their float32 rounding, and `normalize_unit_sphere` centres and scales the float64 values
(`Mesh.positions64`) before rounding, so a mesh far from the origin keeps its shape.
"""

from __future__ import annotations

import io
import re
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from drlab.framework.atomic import atomic_write_bytes, atomic_write_text
from drlab.framework.errors import MeshError

SUPPORTED_EXTENSIONS = (".obj", ".ply")


@dataclass
class Mesh:
    """A triangle mesh.

    vertices: (N, 3) float32. faces: (F, 3) int64, counter-clockwise = outward.
    uvs: optional (N, 2) float32 per-vertex texture coordinates.
    labels: optional (N,) int64 indices into `label_names`.
    source_vertices: optional (N, 3) float64, the positions as read from the file (`load_mesh`
    sets it); `vertices` is their float32 rounding. See `positions64`.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uvs: Optional[np.ndarray] = None
    labels: Optional[np.ndarray] = None
    label_names: tuple = ()
    name: str = ""
    source_vertices: Optional[np.ndarray] = field(default=None, repr=False, compare=False)

    def __post_init__(self):
        self.vertices = np.ascontiguousarray(
            np.asarray(self.vertices, dtype=np.float32).reshape(-1, 3)
        )
        self.faces = np.ascontiguousarray(np.asarray(self.faces, dtype=np.int64).reshape(-1, 3))
        if self.uvs is not None:
            self.uvs = np.ascontiguousarray(np.asarray(self.uvs, dtype=np.float32).reshape(-1, 2))
        if self.labels is not None:
            self.labels = np.ascontiguousarray(np.asarray(self.labels, dtype=np.int64).reshape(-1))
        self.label_names = tuple(self.label_names)
        if self.source_vertices is not None:
            self.source_vertices = np.ascontiguousarray(
                np.asarray(self.source_vertices, dtype=np.float64).reshape(-1, 3)
            )

    def positions64(self) -> np.ndarray:
        """(N, 3) float64 vertex positions: the file's own values when the mesh was loaded by
        `load_mesh` (float32 steps are 0.06 at 1e6: too coarse to centre a small mesh far from
        the origin), else `vertices` widened. The file's values are used only while `vertices`
        is still their rounding, so a caller that edits `vertices` in place gets its edit."""
        s = self.source_vertices
        if (
            s is not None
            and s.shape == self.vertices.shape
            and np.array_equal(s.astype(np.float32), self.vertices)
        ):
            return s
        return self.vertices.astype(np.float64)

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    def to_trimesh(self):
        import trimesh

        return trimesh.Trimesh(self.vertices.astype(np.float64), self.faces, process=False)

    def face_areas(self) -> np.ndarray:
        """(F,) float64 triangle areas, from `positions64` (in the mesh's units, squared)."""
        v = self.positions64()
        tri = v[self.faces]
        return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)

    def face_normals(self) -> np.ndarray:
        """(F, 3) float32 unit face normals (right-hand rule on vertex order; 0 if degenerate)."""
        from drlab.framework.geometry.normals import face_normals

        v, f = torch.from_numpy(self.vertices.astype(np.float64)), torch.from_numpy(self.faces)
        return face_normals(v, f).numpy().astype(np.float32)

    def vertex_normals(self) -> np.ndarray:
        """(N, 3) float32 area-weighted unit vertex normals (0 for isolated vertices)."""
        from drlab.framework.geometry.normals import vertex_normals

        v, f = torch.from_numpy(self.vertices.astype(np.float64)), torch.from_numpy(self.faces)
        return vertex_normals(v, f).numpy().astype(np.float32)

    def with_vertices(self, vertices) -> "Mesh":
        """Same topology, UVs and labels with new (N, 3) vertex positions."""
        vertices = np.asarray(vertices, dtype=np.float32).reshape(-1, 3)
        if vertices.shape[0] != self.n_vertices:
            raise ValueError(
                f"with_vertices: expected {self.n_vertices} vertices, got {vertices.shape[0]}"
            )
        return replace(self, vertices=vertices, source_vertices=None)  # no longer the file's

    def label_mask(self, name: str) -> np.ndarray:
        """(N,) bool: vertices carrying label `name`."""
        if self.labels is None or name not in self.label_names:
            raise KeyError(f"mesh {self.name!r} has no label {name!r} (labels: {self.label_names})")
        return self.labels == self.label_names.index(name)


# ----------------------------------------------------------------------------------------------
# Loading and validation
# ----------------------------------------------------------------------------------------------


def _fail(path, problem: str):
    raise MeshError(f"{path}: {' '.join(str(problem).split())}")


_OBJ_V = re.compile(rb"^[ \t]*v[ \t]", re.M)
_OBJ_V_OK = re.compile(rb"^[ \t]*v[ \t]+\S+[ \t]+\S+[ \t]+\S+", re.M)
_OBJ_F = re.compile(rb"^[ \t]*f[ \t]", re.M)
_OBJ_F_OK = re.compile(rb"^[ \t]*f[ \t]+\S+[ \t]+\S+[ \t]+\S+", re.M)


# OBJ fields are separated by any whitespace; trimesh splits on spaces only (a tab-separated
# file loads as empty) and skips indented lines, so tabs, vertical tabs and form feeds become
# spaces and indentation goes, first (`_obj_plain_whitespace`)
_OBJ_WHITESPACE = bytes.maketrans(b"\t\v\f", b"   ")
_OBJ_INDENT = re.compile(rb"^ +", re.M)


def _obj_plain_whitespace(data: bytes) -> bytes:
    """OBJ text with single-space-separable fields: what trimesh parses."""
    return _OBJ_INDENT.sub(b"", data.translate(_OBJ_WHITESPACE))


def _check_obj_text(path, data: bytes) -> tuple[np.ndarray, np.ndarray]:
    """Cheap structural checks trimesh does not do (it silently drops malformed lines).

    Returns (the `v` positions (N, 3) float64 in file order, the triangles (T, 3) int64, 0-based,
    that the `f` lines describe: see `_obj_triangles`)."""
    n_v = len(_OBJ_V.findall(data))
    n_f = len(_OBJ_F.findall(data))
    bad_v = n_v - len(_OBJ_V_OK.findall(data))
    bad_f = n_f - len(_OBJ_F_OK.findall(data))
    truncated_tail = not data.endswith((b"\n", b"\r"))
    if bad_v or bad_f:
        what = (
            f"{bad_v} vertex line(s) with fewer than 3 coordinates"
            if bad_v
            else f"{bad_f} face line(s) with fewer than 3 vertices"
        )
        hint = " (file truncated mid-line?)" if truncated_tail else ""
        _fail(path, f"malformed OBJ: {what}{hint}")
    # numbers on `v` lines must parse: trimesh would otherwise raise a bare ValueError
    lines = [ln for ln in data.splitlines() if ln.lstrip()[:2] in (b"v ", b"v\t")]
    try:
        raw_v = np.array([ln.split()[1:4] for ln in lines], dtype=np.float64).reshape(-1, 3)
    except ValueError:
        _fail(
            path, "malformed OBJ: a vertex coordinate is not a number (file truncated or corrupt?)"
        )
    return raw_v, _obj_triangles(path, data, raw_v.shape[0])


def _obj_triangles(path, data: bytes, n: int) -> np.ndarray:
    """(T, 3) int64 0-based triangles of the `f` lines of OBJ text with `n` `v` lines, in line
    order, polygons split as trimesh splits them (a quad a b c d into (a, b, c), (c, d, a),
    larger ones as a fan from their first corner). A positive index counts from 1 over all the
    file's vertices, a negative one back from the last vertex read BEFORE its line (the OBJ
    rule; an exporter that writes each object's faces after its vertices relies on it)."""
    lines = data.splitlines()
    # the texture-coordinate / normal references of `f` lines are checked the same way
    total = {b"vt": 0, b"vn": 0}
    for ln in lines:
        head = ln.lstrip()[:3]
        if head in (b"vt ", b"vn "):
            total[head[:2]] += 1
    seen, refs, sizes = 0, [], []
    seen_ref = {b"vt": 0, b"vn": 0}
    for ln in lines:
        head = ln.lstrip()[:3]
        if head[:2] in (b"v ", b"v\t"):
            seen += 1
        elif head in (b"vt ", b"vn "):
            seen_ref[head[:2]] += 1
        elif head[:2] in (b"f ", b"f\t"):
            tok = ln.split()[1:]
            try:
                ints = [int(t.split(b"/")[0]) for t in tok]
            except ValueError:
                _fail(
                    path,
                    "malformed OBJ: a face index is not an integer (file truncated or corrupt?)",
                )
            for i in ints:  # Python ints: also past int64
                if i == 0 or i > n or i < -seen:
                    count, more = (seen, " read before it") if i < 0 else (n, "")
                    _fail(
                        path, f"face index out of range ({_shown(i)} with {count} vertices{more})"
                    )
            if b"/" in ln:
                _check_corner_refs(path, tok, total, seen_ref)
            refs += [i - 1 if i > 0 else seen + i for i in ints]
            sizes.append(len(ints))
    return _split_polygons(np.asarray(refs, np.int64), np.asarray(sizes, np.int64))


def _check_corner_refs(path, tok: list, total: dict, seen: dict) -> None:
    """Refuse a face's `v/vt/vn` corner whose texture-coordinate or normal index is no integer
    or out of range (a positive one over the file's `vt` / `vn` lines, a negative one back
    from the last read before the face), as for the vertex index: loaders otherwise drop the
    UVs silently or fail later with their own message."""
    what = {b"vt": "texture coordinate", b"vn": "normal"}
    for t in tok:
        parts = t.split(b"/")
        for key, part in zip((b"vt", b"vn"), parts[1:3]):
            if not part:
                continue
            try:
                i = int(part)
            except ValueError:
                _fail(path, f"malformed OBJ: a face's {what[key]} index is not an integer")
            if i == 0 or i > total[key] or i < -seen[key]:
                count, more = (seen[key], " read before it") if i < 0 else (total[key], "")
                _fail(
                    path,
                    f"face {what[key]} index out of range ({_shown(i)} with {count} "
                    f"{key.decode()} lines{more})",
                )


def _split_polygons(refs: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """(T, 3) triangles of polygons given as their corners `refs` (sum(sizes),) back to back
    and their corner counts `sizes` (P,), in polygon order: quads as (a, b, c), (c, d, a), other
    polygons as the fan (a, b, c), (a, c, d), ... (trimesh's OBJ convention)."""
    start = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    tris, keys = [], []
    for k in np.unique(sizes).tolist():
        poly = np.flatnonzero(sizes == k)  # (P_k,)
        corners = refs[start[poly][:, None] + np.arange(k)]  # (P_k, k)
        pick = [[0, 1, 2], [2, 3, 0]] if k == 4 else [[0, i, i + 1] for i in range(1, k - 1)]
        tris.append(corners[:, pick].reshape(-1, 3))  # (P_k * (k - 2), 3)
        keys.append((poly[:, None] * sizes.max() + np.arange(k - 2)).reshape(-1))
    if not tris:
        return np.zeros((0, 3), np.int64)
    order = np.argsort(np.concatenate(keys), kind="stable")
    return np.concatenate(tris)[order]


def _ply_header(path, data: bytes) -> dict:
    """Parse a PLY header: {'format': str, 'elements': {name: count} (in file order),
    'properties': {element name: [(property name, is_list)]}, 'header_len': int}."""
    if not data.startswith(b"ply"):
        _fail(path, "not a PLY file (missing 'ply' magic)")
    end = data.find(b"end_header")
    if end < 0:
        _fail(path, "truncated or corrupt PLY: no 'end_header' line")
    header = data[:end].decode("ascii", errors="replace").splitlines()
    fmt, elements, properties, current = None, {}, {}, None
    for line in header:
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format" and len(tok) >= 2:
            fmt = tok[1]
        elif tok[0] == "element" and len(tok) >= 3:
            try:
                elements[tok[1]] = int(tok[2])
            except ValueError:
                _fail(path, f"corrupt PLY header line: {line.strip()!r}")
            current = tok[1]
            properties[current] = []
        elif tok[0] == "property" and len(tok) >= 3 and current is not None:
            properties[current].append((tok[-1], tok[1] == "list"))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        _fail(path, f"corrupt PLY header: unknown format {fmt!r}")
    nl = data.find(b"\n", end)
    return {
        "format": fmt,
        "elements": elements,
        "properties": properties,
        "header_len": (nl + 1) if nl >= 0 else len(data),
    }


def _check_ply_ascii_body(path, data: bytes, info: dict):
    body = data[info["header_len"] :]
    n_lines = sum(1 for ln in body.splitlines() if ln.strip())
    expected = sum(info["elements"].values())
    if n_lines < expected:
        _fail(path, f"truncated PLY: header promises {expected} element lines, file has {n_lines}")


def _check_ply_ascii_faces(path, data: bytes, info: dict):
    """Face indices of an ASCII PLY must lie in 0..(vertex count - 1), checked on the file's
    own numbers.

    trimesh parses the body as float64 and casts it to the declared index type, so an index
    past that type arrives wrapped (3000000000000 as -2147483648; with a `uchar` type, 259 as a
    valid-looking 3). Here the numbers are compared before any cast: as float64 (exact below
    2**53, and past it still above any vertex count), line by line as Python ints where the
    lines differ in layout, and the message shows the file's number. A line that does not parse
    is left to trimesh (it reports it as unreadable)."""
    n_v = info["elements"].get("vertex", 0)
    n_f = info["elements"].get("face", 0)
    props = info["properties"].get("face", [])
    lines = [ln for ln in data[info["header_len"] :].splitlines() if ln.strip()]
    start = 0
    for element, count in info["elements"].items():
        if element == "face":
            break
        start += count
    face_lines = lines[start : start + n_f]
    rows = _ply_face_rows(face_lines, props)
    if rows is not None:
        table, cols = rows
        idx = table[:, cols]
        suspect = np.flatnonzero(~((idx >= 0) & (idx < n_v)).all(axis=1))
    else:  # polygons of several sizes: the lines one by one
        suspect = range(len(face_lines))
    for r in suspect:
        bad = _ply_face_line_bad_index(face_lines[r].split(), props, n_v)
        if bad is not None:
            _fail(path, f"face index out of range ({_shown(bad)} with {n_v} vertices)")


def _ply_face_rows(face_lines: list, props: list) -> Optional[tuple]:
    """(the face lines as a float64 table (F, W), the columns holding vertex indices) when
    every line has the layout of the first (say all triangles), else None."""
    if not face_lines:
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a line that does not parse: None, trimesh says why
        flat = np.fromstring(b" ".join(face_lines), dtype=np.float64, sep=" ")
    if flat.size % len(face_lines):
        return None
    table = flat.reshape(len(face_lines), -1)
    col, cols = 0, []
    for pname, is_list in props:
        if col >= table.shape[1]:
            return None
        if not is_list:
            col += 1
            continue
        k = table[0, col]
        if not (k >= 0 and k == int(k)) or not (table[:, col] == k).all():
            return None
        if pname in ("vertex_indices", "vertex_index"):
            cols += range(col + 1, col + 1 + int(k))
        col += 1 + int(k)
    return (table, cols) if col == table.shape[1] else None


def _ply_face_line_bad_index(tok: list, props: list, n_v: int) -> Optional[int]:
    """The first vertex index outside 0..n_v-1 on one ASCII PLY face line (its tokens, the face
    element's (name, is_list) properties), or None (also when the line does not parse)."""
    i = 0
    try:
        for pname, is_list in props:
            if not is_list:
                i += 1
                continue
            k = int(tok[i])
            refs = [int(t) for t in tok[i + 1 : i + 1 + k]]
            i += 1 + k
            if pname in ("vertex_indices", "vertex_index"):
                return next((r for r in refs if not 0 <= r < n_v), None)
    except (ValueError, IndexError):
        pass
    return None


def _shown(i: int) -> str:
    """An index for a message: in full, or its first digits when it is huge (past int64)."""
    t = str(i)
    return t if len(t) <= 24 else f"{t[:20]}... ({len(t)} digits)"


def _same_order(loaded, raw_v) -> bool:
    v = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=np.float64)
    return v.shape == raw_v.shape and bool(np.array_equal(v, raw_v, equal_nan=True))


def _same_mesh(loaded, raw_v: np.ndarray, tris: np.ndarray) -> bool:
    """Whether trimesh's result holds the file's vertices (N, 3) in file order and its
    triangles (T, 3): it splits an OBJ by material (`usemtl`), repeating the shared vertices,
    and counts a negative index from the end of the file, not from its own line."""
    f = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3)
    return _same_order(loaded, raw_v) and f.shape == tris.shape and bool(np.array_equal(f, tris))


_UTF8_BOM = b"\xef\xbb\xbf"


def _ply_by_plyfile(path: Path):
    """The PLY's vertices and faces as a `trimesh.Trimesh` (process=False; polygons fanned into
    triangles from their first corner, as trimesh does), read by plyfile; None when plyfile
    cannot read it either (a truncated or malformed file: the caller reports trimesh's error).
    For files trimesh's reader refuses: a binary one whose faces mix triangles and quads, or
    one whose faces carry a second list (MeshLab's per-corner texcoord)."""
    import trimesh

    try:
        import plyfile

        data = plyfile.PlyData.read(str(path))
        vert = data["vertex"].data
        v = np.stack([np.asarray(vert[k], np.float64) for k in ("x", "y", "z")], 1)
        face = data["face"].data
        key = next(k for k in ("vertex_indices", "vertex_index") if k in face.dtype.names)
        polys = face[key]
    except Exception:  # noqa: BLE001 (plyfile raises many types on a bad file)
        return None
    if polys.dtype == object:
        sizes = np.fromiter(map(len, polys), np.int64, count=len(polys))
    else:  # every face the same size: one (F, k) array already
        polys = np.asarray(polys).reshape(len(polys), -1)
        sizes = np.full(len(polys), polys.shape[1], np.int64)
    # per corner count k: its faces (their file positions) fanned into k - 2 triangles; then
    # every triangle sorted by (face, fan step), so the faces keep the file's order
    tris, keys = [], []
    for k in np.unique(sizes[sizes >= 3]):
        at = np.flatnonzero(sizes == k)
        g = np.stack(polys[at]) if polys.dtype == object else polys[at]
        for j in range(1, k - 1):
            tris.append(np.stack([g[:, 0], g[:, j], g[:, j + 1]], 1))
            keys.append(at * sizes.max() + j)
    if not tris:
        return None
    order = np.argsort(np.concatenate(keys), kind="stable")
    return trimesh.Trimesh(v, np.concatenate(tris)[order].astype(np.int64), process=False)


def _uv_pairs(uv: np.ndarray) -> Optional[np.ndarray]:
    """(N, 2) texture coordinates from a loader's per-vertex `vt` values (N, k): OBJ allows
    `vt u [v [w]]`, v defaulting to 0 (k = 1) and w dropped (k = 3); None for anything else."""
    if uv.ndim != 2 or uv.shape[1] == 0:
        return None
    if uv.shape[1] == 1:
        return np.concatenate([uv, np.zeros_like(uv)], 1)
    return uv[:, :2]


def load_mesh(path, *, name: Optional[str] = None, warn_degenerate: bool = True) -> Mesh:
    """Load a triangle mesh from .obj or .ply with validation.

    Vertex order is kept (trimesh `process=False`); polygons are fan-triangulated; an OBJ's
    missing .mtl is ignored; UVs are kept when they are per-vertex (one `vt` per `v`, or a PLY
    with `s,t`/`u,v` vertex properties). Raises `MeshError` (one line naming the file) for: a
    missing file, an unsupported extension, an unreadable/garbage/truncated file, an empty mesh,
    NaN/inf vertices, face indices out of range, a radius outside 1e-30..1e30 (of the vertices
    the faces use), coordinates past float32 and a mesh where no face has area. Warns
    (`UserWarning`) when only some faces are degenerate. The float64 coordinates of the file
    are kept in `Mesh.source_vertices` (see `Mesh.positions64`).
    """
    import trimesh

    p = Path(path)
    if not p.exists():
        _fail(p, "file not found")
    if not p.is_file():
        _fail(p, "not a regular file")
    ext = p.suffix.lower()
    if ext not in SUPPORTED_EXTENSIONS:
        _fail(p, f"unsupported mesh format {ext or '(no extension)'!r} (supported: .obj, .ply)")
    try:
        data = p.read_bytes()
    except OSError as e:
        _fail(p, f"cannot read file ({e.strerror or e})")
    if not data.strip():
        _fail(p, "empty file")

    expect_v = None
    raw_v = None
    corner_uvs = False
    tris = None
    ply_info = None
    if ext == ".obj":
        if b"\x00" in data[:4096]:
            _fail(p, "not a text OBJ file (binary data)")
        data = _obj_plain_whitespace(data.removeprefix(_UTF8_BOM))  # a BOM hid the first line
        # one line ending: trimesh and the line regexes do not split on a lone CR (old Mac files)
        data = data.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
        raw_v, tris = _check_obj_text(p, data)
        expect_v = raw_v.shape[0]
        if expect_v == 0:
            _fail(p, "empty mesh: no vertices")
        if len(tris) == 0:
            _fail(p, f"empty mesh: {expect_v} vertices but no faces")
    else:
        ply_info = _ply_header(p, data)
        expect_v = ply_info["elements"].get("vertex", 0)
        # trimesh turns a PLY without faces into a mesh without vertices: say what is missing
        if expect_v == 0:
            _fail(p, "empty mesh: no vertices")
        if not any(ply_info["elements"].get(e, 0) for e in ("face", "tristrips")):
            _fail(p, f"empty mesh: {expect_v} vertices but no faces")
        if ply_info["format"] == "ascii":
            _check_ply_ascii_body(p, data, ply_info)
            _check_ply_ascii_faces(p, data, ply_info)

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            kwargs = dict(process=False, force="mesh")
            if ext == ".obj":  # a missing/broken .mtl never matters
                kwargs.update(skip_materials=True, file_type="obj")

            def source():
                """An OBJ from its whitespace-normalised bytes (a fresh stream per load)."""
                return io.BytesIO(data) if ext == ".obj" else str(p)

            try:
                loaded = trimesh.load(source(), **kwargs)
            except Exception:
                if ext != ".ply":
                    raise
                # trimesh's PLY reader takes every face to have the first one's corner count
                # in binary files and reads one list per face: plyfile reads any layout
                loaded = _ply_by_plyfile(p)
                if loaded is None:
                    raise
            if ext == ".obj" and not _same_order(loaded, raw_v):
                # trimesh re-indexed vertices to make UVs per-vertex (v/vt indices differ):
                # keep the file's vertex order instead and drop the (per-corner) UVs
                try:
                    loaded = trimesh.load(source(), maintain_order=True, **kwargs)
                except (IndexError, ValueError):
                    # trimesh's maintain_order path fails on relative (negative) v/vt/vn
                    # references in a multi-object file; the fallback below reads it
                    loaded = None
                corner_uvs = True
            if ext == ".obj" and (loaded is None or not _same_mesh(loaded, raw_v, tris)):
                # the file's own vertices and triangles (no UVs): see `_same_mesh`
                loaded = trimesh.Trimesh(raw_v, tris, process=False)
                corner_uvs = True
    except MeshError:
        raise
    except Exception as e:  # trimesh raises many types (ValueError, IndexError, KeyError, ...)
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        if isinstance(e, KeyError):  # trimesh indexes the properties it needs by name
            msg = f"no {msg} property where one is needed"
        if ply_info is not None and ply_info["format"] != "ascii" and "unexpected length" in msg:
            # trimesh's binary reader takes every face list to have the first face's length
            _fail(
                p,
                "binary PLY that is truncated or whose faces mix polygon sizes (triangles and "
                "quads: not readable here); save it triangulated, as ASCII PLY or as OBJ",
            )
        _fail(p, f"unreadable or truncated {ext[1:].upper()} file ({msg[:160]})")

    if isinstance(loaded, trimesh.Scene):  # force='mesh' on an empty scene
        geoms = [g for g in loaded.geometry.values() if isinstance(g, trimesh.Trimesh)]
        loaded = trimesh.util.concatenate(geoms) if geoms else trimesh.Trimesh()
    if not isinstance(loaded, trimesh.Trimesh):
        _fail(p, f"file contains no triangle mesh (got {type(loaded).__name__})")

    vertices = np.asarray(loaded.vertices, dtype=np.float64)  # the file's values, unrounded
    faces = (
        np.asarray(loaded.faces, dtype=np.int64).reshape(-1, 3)
        if len(loaded.faces)
        else np.zeros((0, 3), np.int64)
    )
    if vertices.shape[0] == 0 and ply_info is not None:
        _fail(
            p,
            f"none of the {expect_v} vertices its header declares could be read (triangle "
            "strips or another layout the reader does not take: save it as plain triangles)",
        )
    if vertices.shape[0] == 0:
        _fail(p, "empty mesh: no vertices")
    if faces.shape[0] == 0:
        _fail(p, f"empty mesh: {vertices.shape[0]} vertices but no faces")

    if ply_info is not None:
        n_face_promised = ply_info["elements"].get("face", 0)
        if vertices.shape[0] < expect_v:
            _fail(
                p,
                f"truncated PLY: header promises {expect_v} vertices, "
                f"file holds {vertices.shape[0]}",
            )
        if faces.shape[0] < n_face_promised:
            _fail(
                p,
                f"truncated PLY: header promises {n_face_promised} faces, "
                f"file holds {faces.shape[0]}",
            )
    elif expect_v is not None and vertices.shape[0] < expect_v:
        _fail(
            p, f"truncated OBJ: {expect_v} vertex lines but only {vertices.shape[0]} vertices read"
        )

    if faces.min() < 0 or faces.max() >= vertices.shape[0]:
        _fail(
            p,
            f"face index out of range (indices {faces.min()}..{faces.max()}, "
            f"{vertices.shape[0]} vertices)",
        )
    _check_finite(p, vertices, faces)
    # the extent first: every later step squares coordinates (past 1e154 that overflows)
    center, radius = extent(vertices[np.unique(faces)])
    if radius == 0:
        _fail(p, f"no face has area (the {np.unique(faces).size} vertices the faces use coincide)")
    check_radius(p, radius)
    _check_float32_range(p, vertices)
    degenerate = _degenerate_faces(vertices, faces, center, radius)
    if degenerate.all():
        _fail(p, f"no face has area (all {faces.shape[0]} faces are degenerate)")

    uvs = None
    uv = getattr(getattr(loaded, "visual", None), "uv", None)
    if uv is not None and not corner_uvs and len(uv) == len(vertices):
        uvs = _uv_pairs(np.asarray(uv, dtype=np.float32))
    mesh = Mesh(
        vertices=vertices,
        faces=faces,
        uvs=uvs,
        name=name if name is not None else p.stem,
        source_vertices=vertices,
    )
    n_deg = int(degenerate.sum())
    if warn_degenerate and n_deg:
        warnings.warn(f"{p}: {n_deg} degenerate (zero-area) face(s)", UserWarning, stacklevel=2)
    return mesh


# radius (largest distance of a vertex the faces use from the bounding-box centre) of the meshes
# drlab accepts: rendering and fitting work in float32, whose squares leave its range past these
RADIUS_RANGE = (1e-30, 1e30)


def check_radius(where, radius: float):
    """`MeshError` naming `where` unless `radius` (input units) lies in `RADIUS_RANGE`."""
    lo, hi = RADIUS_RANGE
    if not lo <= radius <= hi:
        bounds = f"{lo:.0e} to {hi:.0e}".replace("e+", "e")  # "1e-30 to 1e30"
        _fail(
            where, f"mesh radius {radius:.3g} is outside what float32 rendering supports ({bounds})"
        )


def _check_finite(path, vertices: np.ndarray, faces: np.ndarray):
    """Every vertex (N, 3) finite, used by a face or not: a NaN anywhere marks a bad file."""
    ok = np.isfinite(vertices).all(axis=1)
    if ok.all():
        return
    first = int(np.flatnonzero(~ok)[0])
    unused = "" if (faces == first).any() else ", which no face uses"
    _fail(
        path,
        f"{int((~ok).sum())} vertex position(s) are NaN or infinite (the first is vertex "
        f"{first + 1} of {vertices.shape[0]}, counting from 1{unused})",
    )


def _check_float32_range(path, vertices: np.ndarray):
    """`Mesh.vertices` is float32: a coordinate past its range (3.4e38) would become inf."""
    big = np.abs(vertices) > np.finfo(np.float32).max
    if big.any():
        _fail(
            path,
            f"{int(big.any(axis=1).sum())} vertex position(s) are beyond float32's range "
            f"(|coordinate| up to {float(np.abs(vertices).max()):.3g}, float32 holds 3.4e38)",
        )


def _degenerate_faces(vertices, faces, center, radius) -> np.ndarray:
    """(F,) bool: faces with no area, judged in float64 on the mesh centred and scaled to unit
    radius (so nothing overflows), against each face's own longest edge: area <= 1e-12 x the
    longest edge squared (collinear or coincident corners). Relative to the face and not to the
    mesh's extent, so small faces beside one far outlier vertex are not degenerate."""
    tri = (np.asarray(vertices, np.float64)[faces] - center) / radius  # (F, 3 corners, 3)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    area = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)
    longest2 = np.max([(e1 * e1).sum(1), (e2 * e2).sum(1), ((e2 - e1) ** 2).sum(1)], axis=0)
    return area <= 1e-12 * longest2


def validate_mesh(mesh: Mesh, where: str = "mesh") -> Mesh:
    """Check an in-memory mesh with the same rules as `load_mesh` (raises `MeshError`)."""
    v, f = mesh.vertices, mesh.faces
    if v.shape[0] == 0:
        _fail(where, "empty mesh: no vertices")
    if f.shape[0] == 0:
        _fail(where, "empty mesh: no faces")
    if not np.isfinite(v).all():
        _fail(where, "NaN or infinite vertex positions")
    if f.min() < 0 or f.max() >= v.shape[0]:
        _fail(
            where, f"face index out of range (indices {f.min()}..{f.max()}, {v.shape[0]} vertices)"
        )
    return mesh


def save_mesh(path, mesh: Mesh) -> Path:
    """Write `mesh` as .obj (with `vt` when it has UVs) or .ply, atomically, in vertex order.

    The positions written are `mesh.positions64()`, each to the digits that read back the same
    number: float64 ones (a mesh with `source_vertices`) as Python's shortest round-trip repr
    (binary float64 in a PLY), float32 ones with 9 significant digits. (7 digits moved a vertex
    1e4 units from the origin by up to 5e-3.)"""
    import trimesh

    p = Path(path)
    ext = p.suffix.lower()
    if ext not in SUPPORTED_EXTENSIONS:
        _fail(p, f"unsupported mesh format {ext!r} for writing (supported: .obj, .ply)")
    p.parent.mkdir(parents=True, exist_ok=True)
    v = mesh.positions64()
    wide = v is mesh.source_vertices  # float64 values of their own, not float32 widened
    if ext == ".obj":
        lines = ["# drlab mesh " + mesh.name]
        if wide:
            lines += [f"v {a!r} {b!r} {c!r}" for a, b, c in v.tolist()]
        else:
            lines += [f"v {a:.9g} {b:.9g} {c:.9g}" for a, b, c in v.tolist()]
        f1 = mesh.faces + 1
        if mesh.uvs is not None:
            lines += [f"vt {a:.9g} {b:.9g}" for a, b in mesh.uvs.tolist()]
            lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in f1.tolist()]
        else:
            lines += [f"f {a} {b} {c}" for a, b, c in f1.tolist()]
        atomic_write_text(p, "\n".join(lines) + "\n")
    else:
        tm = trimesh.Trimesh(v if wide else mesh.vertices, mesh.faces, process=False)
        atomic_write_bytes(p, trimesh.exchange.ply.export_ply(tm, encoding="binary"))
    return p


# ----------------------------------------------------------------------------------------------
# Normalisation
# ----------------------------------------------------------------------------------------------


@dataclass
class Normalization:
    """Similarity transform into normalised coordinates: normalised = scale * (p - center).

    `invert` maps normalised points (and therefore every drlab output) back to input coordinates.
    """

    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    scale: float = 1.0

    def __post_init__(self):
        self.center = np.asarray(self.center, dtype=np.float64).reshape(3)
        self.scale = float(self.scale)

    def apply(self, points):
        """Input -> normalised coordinates; numpy (..., 3) or torch tensors."""
        if _is_torch(points):
            c = _torch_like(self.center, points)
            return (points - c) * self.scale
        pts = np.asarray(points)
        return ((pts - self.center) * self.scale).astype(
            pts.dtype if pts.dtype.kind == "f" else np.float64
        )

    def invert(self, points):
        """Normalised -> input coordinates; numpy (..., 3) or torch tensors."""
        if _is_torch(points):
            c = _torch_like(self.center, points)
            return points / self.scale + c
        pts = np.asarray(points)
        return (pts / self.scale + self.center).astype(
            pts.dtype if pts.dtype.kind == "f" else np.float64
        )

    def matrix(self) -> np.ndarray:
        """4x4 homogeneous matrix of `apply`: [[s I, -s c], [0, 1]]."""
        m = np.eye(4)
        m[:3, :3] *= self.scale
        m[:3, 3] = -self.scale * self.center
        return m

    def inverse_matrix(self) -> np.ndarray:
        """4x4 homogeneous matrix of `invert`: [[I/s, c], [0, 1]]."""
        m = np.eye(4)
        m[:3, :3] /= self.scale
        m[:3, 3] = self.center
        return m

    def as_dict(self) -> dict:
        return {
            "center": [float(x) for x in self.center],
            "scale": self.scale,
            "matrix": self.matrix().tolist(),
            "inverse_matrix": self.inverse_matrix().tolist(),
            "convention": "normalized = scale * (input - center)",
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Normalization":
        return cls(center=np.asarray(d["center"], dtype=np.float64), scale=float(d["scale"]))

    @classmethod
    def identity(cls) -> "Normalization":
        return cls(np.zeros(3), 1.0)


def _is_torch(x) -> bool:
    return type(x).__module__.startswith("torch")


def _torch_like(a: np.ndarray, ref):
    import torch

    return torch.as_tensor(a, dtype=ref.dtype, device=ref.device)


def extent(vertices) -> tuple[np.ndarray, float]:
    """(bounding-box centre (3,) float64, radius: the largest distance of a point from it) of
    finite points (N, 3), in their units, without overflow for any finite input (a radius past
    float64's range comes back as inf)."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    lo, hi = v.min(axis=0), v.max(axis=0)
    center = 0.5 * lo + 0.5 * hi  # equals 0.5 * (lo + hi), which overflows past 9e307
    d = v - center
    m = float(np.abs(d).max())
    if m == 0 or 1e-150 < m < 1e150:  # squares stay in range: the plain norm
        return center, float(np.linalg.norm(d, axis=1).max())
    with np.errstate(over="ignore"):
        return center, m * float(np.linalg.norm(d / m, axis=1).max())


def normalization_for(vertices, faces=None) -> Normalization:
    """The unit-sphere normalisation of a point set (N, 3), or of the vertices `faces` (F, 3)
    use when given: the faces with an area (`_degenerate_faces`) where there are any, since
    neither unreferenced vertices nor zero-area faces are drawn, so they must not move the
    framing (a zero-area face out to a far vertex shrank the mesh to nothing in the views).

    center = the axis-aligned bounding-box centre (not the vertex mean: it does not depend on
    how densely a region is tessellated, and it is what LeGO's "centre then divide by the
    largest radius" amounts to for a symmetric head); scale = 1 / (largest distance of a vertex
    from that centre), so every (used) vertex lies in the closed unit ball and one touches the
    sphere. Pass float64 vertices (`Mesh.positions64`) for a mesh far from the origin.
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if faces is not None:
        f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        used = v[np.unique(f)]
        center, radius = extent(used)
        if np.isfinite(radius) and radius > 0:
            flat = _degenerate_faces(v, f, center, radius)
            if flat.any() and not flat.all():
                used = v[np.unique(f[~flat])]
        v = used
    center, radius = extent(v)
    if not np.isfinite(radius) or radius <= 0:
        raise MeshError("cannot normalise a mesh whose vertices all coincide")
    return Normalization(center=center, scale=1.0 / radius)


def normalize_unit_sphere(mesh: Mesh) -> tuple[Mesh, Normalization]:
    """(mesh in normalised coordinates, the transform) of all its vertices, as a point set (see
    `normalization_for`; `drlab render` frames by the vertices the faces use instead). Centred
    and scaled in float64 (`positions64`), rounded to float32 only afterwards."""
    v = mesh.positions64()
    norm = normalization_for(v)
    return mesh.with_vertices(norm.apply(v)), norm


def self_intersections(vertices, faces, max_report: Optional[int] = None) -> np.ndarray:
    """Pairs (edge index into the unique-edge list, face index) where a mesh edge crosses a face
    it does not touch: (K, 2) int64, empty for a surface without self-intersections.

    Every transversal triangle-triangle intersection makes an edge of one triangle cross the
    other, so this is an exact test up to coplanar touching. Vectorised: candidate pairs come from
    a KD-tree over face centroids (radius = the longest edge), then a segment/triangle test.
    """
    from scipy.spatial import cKDTree

    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    edges = np.unique(
        np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1), axis=0
    )
    tri = v[f]
    cen = tri.mean(1)
    e_mid = 0.5 * (v[edges[:, 0]] + v[edges[:, 1]])
    e_len = np.linalg.norm(v[edges[:, 1]] - v[edges[:, 0]], axis=1)
    f_rad = np.linalg.norm(tri - cen[:, None], axis=2).max(1)
    radius = 0.5 * e_len.max() + f_rad.max() + 1e-9
    pairs = cKDTree(e_mid).sparse_distance_matrix(cKDTree(cen), radius, output_type="ndarray")
    ei = pairs["i"].astype(np.int64)
    fi = pairs["j"].astype(np.int64)
    # keep pairs whose bounding spheres overlap
    keep = pairs["v"] <= 0.5 * e_len[ei] + f_rad[fi] + 1e-9
    ei, fi = ei[keep], fi[keep]
    # drop faces that share a vertex with the edge
    fe = f[fi]
    a, b = edges[ei, 0], edges[ei, 1]
    touch = (fe == a[:, None]).any(1) | (fe == b[:, None]).any(1)
    ei, fi = ei[~touch], fi[~touch]
    p0, p1 = v[edges[ei, 0]], v[edges[ei, 1]]
    t0, t1, t2 = tri[fi, 0], tri[fi, 1], tri[fi, 2]
    d = p1 - p0
    e1, e2 = t1 - t0, t2 - t0
    h = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, h)
    ok = np.abs(det) > 1e-14
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = p0 - t0
    uu = np.einsum("ij,ij->i", s, h) * inv
    q = np.cross(s, e1)
    vv = np.einsum("ij,ij->i", d, q) * inv
    tt = np.einsum("ij,ij->i", e2, q) * inv
    eps = 1e-9
    hit = ok & (uu >= -eps) & (vv >= -eps) & (uu + vv <= 1 + eps) & (tt > eps) & (tt < 1 - eps)
    out = np.stack([ei[hit], fi[hit]], 1)
    return out[:max_report] if max_report else out
