"""Load user-supplied FLAME-layout face models (.pkl or .npz) as a `FaceModel`.

    from drlab.framework.faces.flame import load_flame
    fm = load_flame("generic_model.pkl")            # FLAME 2020: 300 shape + 100 expression
    fm = load_flame("my_model.npz", n_shape=50)

Layout: `v_template` (N,3), `shapedirs` (N,3,K) holding the shape components first and the
expression components after them (FLAME 2020: K = 400 = 300 + 100; `n_shape` sets the split),
`f` (F,3). An .npz may also hold `exprdirs` (N,3,K_e) (then `shapedirs` is shape only),
`labels` (N,) ints into `label_names` (default: drlab's six labels; a model without labels has
the one label skin, so asking it for "nose" is an error, not an empty mask), `pivots` (4,3) in
the order left_eye, right_eye, nose, mouth, and `expression_names`. Labels may also come from a
side-car file `<stem>_labels.npz` (keys `labels`, optional `label_names`, `pivots`) or
`labels_path=`.

FLAME's `generic_model.pkl` pickles chumpy objects (`chumpy.ch.Ch`) and scipy sparse matrices.
It is read WITHOUT chumpy through `SafeUnpickler`: a restricted `pickle.Unpickler` whose
`find_class` maps every `chumpy.*` class to a stub that keeps the pickled state (the array is
under key `x`), allows a fixed list of numpy / scipy.sparse reconstruction globals, and refuses
every other global (so a pickle cannot run code: no `os.system`, `builtins.eval`, ...). Refusals
and malformed files raise `MeshError` with a one-line message naming the file.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from drlab.framework.errors import MeshError
from drlab.framework.faces.model import (
    LABEL_NAMES,
    PIVOT_NAMES,
    FaceModel,
    compute_pivots,
    front_surface_z,
)
from drlab.framework.geometry.mesh import normalization_for

# ----------------------------------------------------------------------------------------------
# Restricted unpickling
# ----------------------------------------------------------------------------------------------


class ChumpyStub:
    """Stand-in for any chumpy class: records constructor args and pickled state."""

    _chumpy_class = "chumpy.ch.Ch"

    def __init__(self, *args, **kwargs):
        self.__dict__["_args"] = args
        self.__dict__["_kwargs"] = kwargs

    def __setstate__(self, state):
        if isinstance(state, tuple) and len(state) == 2 and isinstance(state[1], dict):
            state = {**(state[0] or {}), **state[1]}  # (dict state, slot state)
        if isinstance(state, dict):
            self.__dict__.update(state)
        else:
            self.__dict__["_state"] = state

    def to_array(self) -> np.ndarray:
        d = self.__dict__
        for key in ("x", "_x", "r"):
            if key in d:
                return np.asarray(_to_plain(d[key]))
        args = d.get("_args", ())
        if args:
            return np.asarray(_to_plain(args[0]))
        if "_state" in d:
            return np.asarray(_to_plain(d["_state"]))
        raise ValueError(
            f"chumpy object {self._chumpy_class} holds no stored array (a derived "
            f"expression); re-save the model with plain numpy arrays"
        )


def _chumpy_stub_class(module: str, name: str):
    return type(
        name,
        (ChumpyStub,),
        {"_chumpy_class": f"{module}.{name}", "__module__": "drlab_chumpy_stub"},
    )


def _safe_reconstructor(cls, base, state):
    """copyreg._reconstructor for protocols 0/1, restricted to allowed classes."""
    if not isinstance(cls, type) or not (issubclass(cls, ChumpyStub) or cls in _ALLOWED_CLASSES):
        raise pickle.UnpicklingError(f"refusing to reconstruct {cls!r}")
    if base is object:
        obj = object.__new__(cls)
    else:
        obj = base.__new__(cls, state)
        if base.__init__ != object.__init__:
            base.__init__(obj, state)
    return obj


def _safe_codecs_encode(obj, encoding="utf-8", errors="strict"):
    """_codecs.encode as protocol-2 pickles use it for bytes: str -> bytes, nothing else."""
    if not isinstance(obj, str) or not isinstance(encoding, str):
        raise pickle.UnpicklingError("refusing _codecs.encode on a non-string")
    return obj.encode(encoding, errors)


def _allowed_globals() -> dict:
    import importlib

    def mod(*names):
        for n in names:
            try:
                return importlib.import_module(n)
            except ImportError:
                continue
        return None

    multiarray = mod("numpy._core.multiarray", "numpy.core.multiarray")
    numeric = mod("numpy._core.numeric", "numpy.core.numeric")
    out = {}
    for m in ("numpy.core.multiarray", "numpy._core.multiarray"):
        out[(m, "_reconstruct")] = getattr(multiarray, "_reconstruct", None)
        out[(m, "scalar")] = getattr(multiarray, "scalar", None)
    for m in ("numpy.core.numeric", "numpy._core.numeric"):
        out[(m, "_frombuffer")] = getattr(numeric, "_frombuffer", None)
    out[("numpy", "ndarray")] = np.ndarray
    out[("numpy", "dtype")] = np.dtype
    out[("numpy", "float64")] = np.float64
    out[("numpy", "float32")] = np.float32
    out[("numpy", "int64")] = np.int64
    out[("numpy", "int32")] = np.int32
    out[("numpy", "uint32")] = np.uint32
    for m in (
        "builtins",
        "__builtin__",
    ):  # harmless constructors (protocol <= 3 pickles sets this way)
        for n, obj in (
            ("set", set),
            ("frozenset", frozenset),
            ("bytearray", bytearray),
            ("complex", complex),
            ("slice", slice),
            ("object", object),
        ):
            out[(m, n)] = obj
    out[("_codecs", "encode")] = _safe_codecs_encode
    out[("copyreg", "_reconstructor")] = _safe_reconstructor
    out[("copy_reg", "_reconstructor")] = _safe_reconstructor
    import scipy.sparse as sp

    for cname in SPARSE_CLASSES:
        cls = getattr(sp, cname)
        short = cname.split("_")[0]
        for mod in (
            "scipy.sparse",
            f"scipy.sparse.{short}",
            f"scipy.sparse._{short}",
            f"scipy.sparse.{short}_matrix",
            f"scipy.sparse._{short}_matrix",
        ):
            out[(mod, cname)] = cls
    return {k: v for k, v in out.items() if v is not None}


_ALLOWED = None
_ALLOWED_CLASSES: tuple = ()
#: the scipy.sparse classes a face-model pickle may hold (FLAME's J_regressor is csc). Each is
#: rebuilt from its checked arrays (`check_sparse`) before anything reads it.
SPARSE_CLASSES = ("csc_matrix", "csr_matrix", "coo_matrix")
#: the most elements a matrix of a face model may have when made dense (FLAME 2020's shapedirs:
#: 5023 * 3 * 400 = 6.0e6)
MAX_DENSE_ELEMENTS = 2**27


class SafeUnpickler(pickle.Unpickler):
    """Unpickler that allows only numpy arrays, scipy sparse matrices and chumpy stubs."""

    def find_class(self, module, name):
        global _ALLOWED, _ALLOWED_CLASSES
        if _ALLOWED is None:
            _ALLOWED = _allowed_globals()
            _ALLOWED_CLASSES = tuple(v for v in _ALLOWED.values() if isinstance(v, type))
        if module == "chumpy" or module.startswith("chumpy."):
            return _chumpy_stub_class(module, name)
        key = (module, name)
        if key in _ALLOWED:
            return _ALLOWED[key]
        raise pickle.UnpicklingError(
            f"refusing to unpickle global '{module}.{name}' "
            f"(only numpy / scipy.sparse arrays and chumpy objects are allowed)"
        )


def _to_plain(obj):
    """Recursively turn chumpy stubs into numpy arrays (dicts/lists/tuples walked)."""
    if isinstance(obj, ChumpyStub):
        return obj.to_array()
    if isinstance(obj, dict):
        return {k: _to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_plain(v) for v in obj)
    return obj


class BadArrayError(ValueError):
    """An array in a face-model file that fails its checks (message: where and why)."""


def _is_sparse(obj) -> bool:
    import scipy.sparse as sp

    return isinstance(obj, sp.spmatrix) or type(obj).__module__.startswith("scipy.sparse")


def _plain_array(x, what: str, kinds: str, ndim: int) -> np.ndarray:
    if not isinstance(x, np.ndarray):
        raise BadArrayError(f"{what} is not an array (got {type(x).__name__})")
    if x.dtype.kind not in kinds or x.ndim != ndim:
        raise BadArrayError(
            f"{what} must be a {ndim}-D {'integer' if kinds == 'iu' else 'numeric'} "
            f"array, got {x.dtype} with shape {x.shape}"
        )
    return x


def check_sparse(obj, where: str):
    """A scipy sparse matrix rebuilt from its pickled arrays after checking them, so a hostile
    pickle cannot make ``toarray()`` read or write out of bounds: shape two non-negative ints
    within `MAX_DENSE_ELEMENTS`; csr/csc: ``indptr`` of length major + 1, starting at 0,
    non-decreasing, ending at ``len(indices) == len(data)``, ``indices`` in [0, minor); coo:
    ``row``/``col`` in range and as long as ``data``; data numeric and finite. Raises
    `BadArrayError` naming `where` and the problem."""
    import scipy.sparse as sp

    cls = type(obj)
    name = cls.__name__
    if name not in SPARSE_CLASSES or cls is not getattr(sp, name):
        raise BadArrayError(f"{where}: unsupported sparse matrix type {name}")
    d = obj.__dict__
    shape = d.get("_shape")
    if (
        not isinstance(shape, tuple)
        or len(shape) != 2
        or not all(isinstance(n, (int, np.integer)) and not isinstance(n, bool) for n in shape)
        or min(shape) < 0
    ):
        raise BadArrayError(f"{where}: sparse matrix with a bad shape {shape!r}")
    rows, cols = int(shape[0]), int(shape[1])
    if rows * cols > MAX_DENSE_ELEMENTS:
        raise BadArrayError(f"{where}: sparse matrix of shape {shape} is too large to use")
    data = _plain_array(d.get("data"), f"{where}: sparse data", "biuf", 1)
    if not np.isfinite(data).all():
        raise BadArrayError(f"{where}: sparse matrix holds NaN or infinite values")
    if name == "coo_matrix":
        coords = d.get("coords")
        if coords is None:  # pickles of scipy < 1.13
            coords = (d.get("row"), d.get("col"))
        if not isinstance(coords, tuple) or len(coords) != 2:
            raise BadArrayError(f"{where}: coo matrix without (row, col) coordinates")
        r = _plain_array(coords[0], f"{where}: coo row", "iu", 1)
        c = _plain_array(coords[1], f"{where}: coo col", "iu", 1)
        if not len(r) == len(c) == len(data):
            raise BadArrayError(f"{where}: coo row/col/data lengths differ")
        if len(r) and (r.min() < 0 or r.max() >= rows or c.min() < 0 or c.max() >= cols):
            raise BadArrayError(f"{where}: coo index out of range for shape {shape}")
        return sp.coo_matrix((data.copy(), (r.astype(np.int64), c.astype(np.int64))), shape=shape)
    major, minor = (rows, cols) if name == "csr_matrix" else (cols, rows)
    indptr = _plain_array(d.get("indptr"), f"{where}: sparse indptr", "iu", 1)
    indices = _plain_array(d.get("indices"), f"{where}: sparse indices", "iu", 1)
    if len(indptr) != major + 1:
        raise BadArrayError(
            f"{where}: sparse indptr has length {len(indptr)}, expected {major + 1}"
        )
    ip = indptr.astype(np.int64)
    if ip[0] != 0 or (np.diff(ip) < 0).any():
        raise BadArrayError(f"{where}: sparse indptr must start at 0 and never decrease")
    if not ip[-1] == len(indices) == len(data):
        raise BadArrayError(
            f"{where}: sparse indptr ends at {ip[-1]} with {len(indices)} indices and "
            f"{len(data)} values"
        )
    if len(indices) and (indices.min() < 0 or int(indices.max()) >= minor):
        raise BadArrayError(f"{where}: sparse index out of range (0..{minor - 1})")
    return cls((data.copy(), indices.astype(np.int64), ip), shape=shape)


def _check_tree(obj, where: str = "", depth: int = 0):
    """`obj` with every sparse matrix in it (dict values, list/tuple items) replaced by its
    checked rebuild (`check_sparse`); a matrix nested in anything else is refused."""
    if depth > 50:
        raise BadArrayError("nested too deeply")
    if _is_sparse(obj):
        return check_sparse(obj, where or "pickle")
    if isinstance(obj, dict):
        return {k: _check_tree(v, f"key '{k}'", depth + 1) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_check_tree(v, where, depth + 1) for v in obj)
    if isinstance(obj, ChumpyStub):
        for k, v in list(obj.__dict__.items()):
            obj.__dict__[k] = _check_tree(v, where, depth + 1)
        return obj
    if isinstance(obj, np.ndarray) and obj.dtype.kind == "O":
        for x in obj.flat:
            if _is_sparse(x):
                raise BadArrayError(f"{where}: sparse matrix inside an object array")
    return obj


def safe_load_pickle(path) -> object:
    """Load a pickle with `SafeUnpickler` (latin1 for Python-2 pickles such as FLAME's); every
    scipy sparse matrix in it is checked and rebuilt (`check_sparse`) before it is returned."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise MeshError(f"{p}: cannot read file ({e.strerror or e})") from None
    try:
        obj = SafeUnpickler(io.BytesIO(data), encoding="latin1").load()
        return _to_plain(_check_tree(obj))
    except BadArrayError as e:
        raise MeshError(f"{p}: {e}") from None
    except pickle.UnpicklingError as e:
        raise MeshError(f"{p}: {str(e).splitlines()[0] if str(e) else 'corrupt pickle'}") from None
    except MemoryError:
        raise MeshError(f"{p}: not enough memory to read the face model") from None
    except (
        EOFError,
        ValueError,
        TypeError,
        AttributeError,
        IndexError,
        KeyError,
        ImportError,
        OverflowError,
        UnicodeDecodeError,
        RecursionError,
    ) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise MeshError(f"{p}: unreadable or truncated pickle ({msg[:160]})") from None


# ----------------------------------------------------------------------------------------------
# Loader
# ----------------------------------------------------------------------------------------------


def _array(d, key, path, required=True):
    if key not in d:
        if required:
            raise MeshError(f"{path}: missing key '{key}' (have: {', '.join(sorted(map(str, d)))})")
        return None
    v = d[key]
    if _is_sparse(v):  # checked and rebuilt by safe_load_pickle; checked again (cheap)
        try:
            v = check_sparse(v, f"key '{key}'").toarray()
        except BadArrayError as e:
            raise MeshError(f"{path}: {e}") from None
    try:
        a = np.asarray(v)
    except Exception as e:
        raise MeshError(f"{path}: key '{key}' is not an array ({str(e)[:120]})") from None
    if a.dtype.kind not in "biuf":
        raise MeshError(f"{path}: key '{key}' must be a numeric array, got {a.dtype} {a.shape}")
    if a.size > MAX_DENSE_ELEMENTS:
        raise MeshError(f"{path}: key '{key}' is too large ({a.size} elements)")
    return a


def _names(d, key, path, default):
    """A tuple of strings from `key` (a list / tuple / 1-D array of str), else `default`."""
    if key not in d:
        return default
    v = d[key]
    if isinstance(v, np.ndarray) and v.ndim == 1 and v.dtype.kind in "US":
        v = v.tolist()
    if not isinstance(v, (list, tuple)) or not all(isinstance(x, (str, bytes)) for x in v):
        raise MeshError(f"{path}: key '{key}' must be a list of names")
    return tuple(x.decode("latin1") if isinstance(x, bytes) else x for x in v)


#: the keys `load_flame` reads (model file and labels side-car); an .npz's other members (posedirs,
#: J_regressor, weights, textures, ...) are never decompressed
USED_KEYS = (
    "v_template",
    "shapedirs",
    "exprdirs",
    "f",
    "labels",
    "label_names",
    "pivots",
    "expression_names",
)
#: the largest face-model file read (FLAME 2020's generic_model.pkl: ~50 MB)
MAX_FILE_BYTES = 2**31


def _npz_member_shape(z, key: str) -> tuple:
    """The shape an .npz member's .npy header declares, read without loading its data."""
    with z.zip.open(f"{key}.npy") as fh:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, _, _ = np.lib.format.read_array_header_1_0(fh)
        else:
            shape, _, _ = np.lib.format.read_array_header_2_0(fh)
    return tuple(shape)


def _check_member_size(path: Path, key: str, shape: tuple) -> None:
    """Refuse an array whose declared shape exceeds `MAX_DENSE_ELEMENTS` before allocating it."""
    n = int(np.prod([int(s) for s in shape], dtype=object)) if shape else 1
    if n > MAX_DENSE_ELEMENTS:
        raise MeshError(
            f"{path}: key '{key}' is too large ({n} elements of shape {shape}; "
            f"a face model may have at most {MAX_DENSE_ELEMENTS} per array)"
        )


def _read_npz(path: Path) -> dict:
    """The `USED_KEYS` members of an .npz, each refused by its header when too large (a
    compressed file of a few kB can declare gigabytes), without pickle."""
    try:
        with np.load(path, allow_pickle=False) as z:
            keys = [k for k in z.files if k in USED_KEYS]
            for k in keys:
                _check_member_size(path, k, _npz_member_shape(z, k))
            return {k: z[k] for k in keys}
    except MeshError:
        raise
    except MemoryError:
        raise MeshError(f"{path}: not enough memory to read the face model") from None
    except ValueError as e:
        raise MeshError(
            f"{path}: npz holds object arrays, which are not allowed "
            f"({str(e).splitlines()[0][:120]})"
        ) from None
    except Exception as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise MeshError(f"{path}: unreadable or truncated npz file ({msg[:160]})") from None


def _check_file_size(path: Path) -> None:
    """Refuse a file over `MAX_FILE_BYTES` before reading it (one line, not a MemoryError)."""
    try:
        size = path.stat().st_size
    except OSError as e:
        raise MeshError(f"{path}: cannot read file ({e.strerror or e})") from None
    if size > MAX_FILE_BYTES:
        raise MeshError(
            f"{path}: file is too large for a face model ({size / 2**30:.1f} GiB, "
            f"at most {MAX_FILE_BYTES / 2**30:.0f} GiB)"
        )


def _read_any(path: Path) -> dict:
    ext = path.suffix.lower()
    if ext in (".npz", ".pkl", ".pickle"):
        _check_file_size(path)
    if ext == ".npz":
        return _read_npz(path)
    if ext in (".pkl", ".pickle"):
        obj = safe_load_pickle(path)
        if not isinstance(obj, dict):
            raise MeshError(f"{path}: expected a dict of arrays, got {type(obj).__name__}")
        return obj
    raise MeshError(f"{path}: unsupported face-model format {ext!r} (supported: .pkl, .npz)")


def load_flame(
    path,
    n_shape: int = 300,
    n_expr: Optional[int] = None,
    labels_path=None,
    normalize: bool = True,
    name: Optional[str] = None,
) -> FaceModel:
    """A `FaceModel` from a FLAME-layout file (see the module docstring).

    n_shape: how many of `shapedirs`' components are identity (the rest are expression, capped
    by `n_expr`); FLAME 2020 = 300. A file with fewer components than `n_shape` gets all of them
    as shape and no expression unless it has `exprdirs`.
    normalize (default True): move the model into drlab's normalised coordinates (bounding-box
    centre at the origin, farthest vertex on the unit sphere), which `FaceModel`, the rigs'
    camera distances and the experiments assume; directions and pivots are scaled by the same
    factor and `FaceModel.normalization` maps results back (`.invert`: normalised -> the file's
    units, metres for FLAME). False keeps the file's units: a FLAME head (radius ~0.1 m) is
    then a speck in the rigs' full views, one in millimetres puts their cameras inside it.
    Values that do not fit float32 (|x| > 3.4e38, after normalisation) are refused.
    Labels: `labels` key, else `labels_path` / `<stem>_labels.npz`, else all `skin`. Pivots:
    `pivots` key, else centroids of the eye/nose/lip labels, else LeGO's normalised positions
    (eyes (+-0.25, 0.2), nose (0, 0), mouth (0, -0.25)) mapped into the model's coordinates and
    pushed onto its front (+z) surface.
    """
    p = Path(path)
    if not p.exists():
        raise MeshError(f"{p}: file not found")
    if int(n_shape) < 0 or (n_expr is not None and int(n_expr) < 0):
        raise MeshError(f"{p}: n_shape and n_expr must be >= 0")
    d = _read_any(p)
    v = _array(d, "v_template", p).astype(np.float64)
    sd = _array(d, "shapedirs", p).astype(np.float64)
    f = _array(d, "f", p)
    ed = _array(d, "exprdirs", p, required=False)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] == 0:
        raise MeshError(f"{p}: v_template must have shape (N, 3), got {v.shape}")
    N = v.shape[0]
    if sd.ndim == 2 and sd.shape[0] == 3 * N:  # (3N, K) flattened layout
        sd = sd.reshape(N, 3, -1)
    if sd.ndim != 3 or sd.shape[:2] != (N, 3):
        raise MeshError(f"{p}: shapedirs must have shape ({N}, 3, K), got {sd.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0 or f.dtype.kind not in "iu":
        raise MeshError(f"{p}: f must be an integer (F, 3) array, got {f.dtype} {f.shape}")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= N:
        raise MeshError(
            f"{p}: face index out of range (indices {f.min()}..{f.max()}, {N} vertices)"
        )
    if not np.isfinite(v).all() or not np.isfinite(sd).all():
        raise MeshError(f"{p}: NaN or infinite values in v_template/shapedirs")
    if ed is not None:
        ed = ed.astype(np.float64)
        if not np.isfinite(ed).all():
            raise MeshError(f"{p}: NaN or infinite values in exprdirs")
        if ed.ndim != 3 or ed.shape[:2] != (N, 3):
            raise MeshError(f"{p}: exprdirs must have shape ({N}, 3, K), got {ed.shape}")
        shp, exp = sd, ed
    else:
        k = min(int(n_shape), sd.shape[2])
        shp, exp = sd[:, :, :k], sd[:, :, k:]
    if n_expr is not None:
        exp = exp[:, :, : int(n_expr)]

    # labels
    side = None
    lab = _array(d, "labels", p, required=False)
    names = _names(d, "label_names", p, LABEL_NAMES)
    sidecar = Path(labels_path) if labels_path is not None else p.with_name(p.stem + "_labels.npz")
    if lab is None and (labels_path is not None or sidecar.exists()):
        if not sidecar.exists():
            raise MeshError(f"{sidecar}: labels file not found")
        side = _read_any(sidecar)
        lab = _array(side, "labels", sidecar)
        names = _names(side, "label_names", sidecar, names)
    if lab is None:  # no labels: one label, skin (not drlab's six, which would all be empty)
        lab, names = np.zeros(N, dtype=np.int64), ("skin",)
    if lab.dtype.kind not in "iu":
        raise MeshError(f"{p}: labels must be integers, got {lab.dtype}")
    lab = np.asarray(lab).astype(np.int64).reshape(-1)
    if not names or lab.shape[0] != N or lab.min() < 0 or lab.max() >= len(names):
        raise MeshError(f"{p}: labels must be {N} ints in [0, {len(names)})")

    norm = normalization_for(v) if normalize else None
    if norm is not None:
        v = norm.apply(v)
        shp, exp = shp * norm.scale, exp * norm.scale
    _check_float32_range(p, {"v_template": v, "shapedirs": shp, "exprdirs": exp})

    # pivots
    piv_arr = _array(d, "pivots", p, required=False)
    if piv_arr is None and side is not None and "pivots" in side:
        piv_arr = _array(side, "pivots", sidecar)
    if piv_arr is not None:
        if piv_arr.size != 3 * len(PIVOT_NAMES) or not np.isfinite(piv_arr).all():
            raise MeshError(
                f"{p}: pivots must be (4, 3) finite, in the order {', '.join(PIVOT_NAMES)}"
            )
        piv_arr = np.asarray(piv_arr, dtype=np.float64).reshape(-1, 3)
        if piv_arr.shape[0] != len(PIVOT_NAMES):
            raise MeshError(f"{p}: pivots must be (4, 3) in the order {', '.join(PIVOT_NAMES)}")
        if norm is not None:
            piv_arr = norm.apply(piv_arr)
        pivots = dict(zip(PIVOT_NAMES, piv_arr))
    else:
        pivots = {}
        if set(LABEL_NAMES[1:]).issubset(names) and (lab > 0).any():
            pivots = compute_pivots(v, f, lab, names)
        missing = [k for k in PIVOT_NAMES if k not in pivots]
        if missing:
            pivots.update({k: val for k, val in heuristic_pivots(v, f).items() if k in missing})

    _check_float32_range(p, pivots)
    expr_names = _names(d, "expression_names", p, ())
    if len(expr_names) != exp.shape[2]:
        expr_names = tuple(f"expr_{i:03d}" for i in range(exp.shape[2]))
    f32 = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))
    return FaceModel(
        template=f32(v),
        shapedirs=f32(shp),
        exprdirs=f32(exp),
        faces=torch.from_numpy(f),
        labels=torch.from_numpy(lab),
        label_names=names,
        pivots={k: f32(np.asarray(val)) for k, val in pivots.items()},
        expression_names=expr_names,
        shape_names=tuple(f"shape_{i:03d}" for i in range(shp.shape[2])),
        uvs=None,
        name=name if name is not None else p.stem,
        normalization=norm,
    )


def _check_float32_range(path: Path, arrays: dict) -> None:
    """Refuse arrays (name -> float64 array) with values past float32's range: the model is
    used in float32, where they would become inf."""
    big = float(np.finfo(np.float32).max)
    for key, a in arrays.items():
        a = np.asarray(a)
        if a.size and np.abs(a).max() > big:
            raise MeshError(f"{path}: '{key}' has values beyond float32's range (|x| > 3.4e38)")


LEGO_PIVOTS_XY = {
    "left_eye": (0.25, 0.2),
    "right_eye": (-0.25, 0.2),
    "nose": (0.0, 0.0),
    "mouth": (0.0, -0.25),
}


def heuristic_pivots(vertices, faces) -> dict:
    """Landmark-free pivots: LeGO's normalised (x, y) positions mapped into the mesh's
    coordinates (bounding-box centre / max radius, as LeGO normalises), z on the front surface."""
    v = np.asarray(vertices, dtype=np.float64)
    norm = normalization_for(v)
    out = {}
    for k, (x, y) in LEGO_PIVOTS_XY.items():
        q = norm.invert(np.array([x, y, 0.0]))
        z = front_surface_z(v, np.asarray(faces), q[None, :2])[0]
        out[k] = np.array([q[0], q[1], z if np.isfinite(z) else v[:, 2].max()])
    return out
