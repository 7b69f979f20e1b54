"""External NEO-3DF targets (``target_png=`` / ``target_camera=``): read, checked and placed in
the face model's frame before the run directory exists.

    targets = load_external("a.png,b.png", "a.json,b.json", face_model)  # list of Target

On top of `scenes.face_segments.load_targets` (file formats, label values, sizes):

* the label file must be a PNG (a JPEG renamed .png loses its label ids to compression);
* every camera must be usable: integer ``width`` / ``height`` of MIN_PX..MAX_PX pixels, a
  rotation that is orthonormal with determinant +1 (no scale, shear or mirror);
* a `drlab render` manifest records the mesh's ``normalization`` (``normalized = scale *
  (input - center)``) and its cameras in the mesh's own coordinates (mm, a translated or
  turned-about head...). When that frame is not the face model's (scale off by more than
  FRAME_SCALE_TOL, centre off by more than FRAME_SHIFT_TOL model radii) the cameras are mapped
  from the mesh's normalised frame into the model's, so the mean face sits where the user's
  head did; one warning says so;
* the face model must be in view: the mean face's projected bounding box must overlap the
  target's face pixels (else the fit would silently fit nothing), and a segment the target
  lacks is named in a warning (the fit pulls that part toward nothing).

Every problem raises `DrlabInputError` naming the file and what is wrong (one line).
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from drlab.framework.errors import DrlabInputError

#: smallest / largest target side in pixels (the coarse level needs 8; a face needs more)
MIN_PX, MAX_PX = 16, 4096
#: mesh frames closer than this to the model's are used as they are (no mapping)
FRAME_SCALE_TOL = 0.1  # relative scale difference
FRAME_SHIFT_TOL = 0.1  # centre distance in model radii
#: below this bounding-box IoU of mean face and target the fit starts far away: a warning
LOW_OVERLAP = 0.3
#: mean face and target face differing in size (box side) by more than this: refused
MAX_SIZE_RATIO = 4.0


def check_is_png(path: Path) -> None:
    """Refuse a label file whose content is not PNG (e.g. a JPEG renamed .png)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            fmt = im.format
    except (UnidentifiedImageError, OSError, ValueError):
        return  # load_targets names the problem
    if fmt != "PNG":
        raise DrlabInputError(
            f"{path}: is a {fmt} file, not a PNG (label ids must be stored losslessly)"
        )


def _views_of(doc: object) -> list:
    """The view dicts of a camera JSON document (a manifest's views, or the bare view)."""
    if isinstance(doc, dict) and isinstance(doc.get("views"), list):
        return [v for v in doc["views"] if isinstance(v, dict)]
    return [doc] if isinstance(doc, dict) else []


def check_view_sizes(path: Path, doc: object) -> None:
    """Refuse a view whose width / height is not an integer (bool, 64.7, "64")."""
    for v in _views_of(doc):
        for key in ("width", "height"):
            x = v.get(key)
            if x is not None and (isinstance(x, bool) or not isinstance(x, int)):
                raise DrlabInputError(f"{path}: camera {key}={x!r}: must be an integer (pixels)")


def camera_problem(cam) -> Optional[str]:
    """Why `cam` (a `framework.render.cameras.Camera`) cannot image a target (None: fine)."""
    if not (MIN_PX <= cam.width <= MAX_PX and MIN_PX <= cam.height <= MAX_PX):
        return f"{cam.width}x{cam.height} px: each side must be {MIN_PX}..{MAX_PX}"
    m = np.asarray(cam.to_world, dtype=np.float64)
    R = m[:3, :3]
    if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-6):
        return "to_world's last row must be [0, 0, 0, 1]"
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > 1e-3:
        return f"to_world's rotation is not orthonormal (|R^T R - I| = {err:.3g}: scale or shear)"
    if np.linalg.det(R) < 0:
        return "to_world's rotation is a mirror (determinant -1)"
    return None


def model_normalization(face_model):
    """`Normalization` of the face model's template (what `drlab render builtin:face` records)."""
    from drlab.framework.geometry.mesh import normalization_for

    return normalization_for(face_model.template.double().numpy(), face_model.faces.numpy())


def frame_mapping(doc: object, model_norm) -> Optional[np.ndarray]:
    """4x4 similarity from the manifest mesh's coordinates into the face model's (None: the
    document records no normalisation, or one close to the model's: cameras used as given).

    mesh point p -> model point c_m + s_u / s_m * (p - c_u), with (c, s) the normalisations'
    centres and scales (`normalized = s * (p - c)`): the two normalised frames are identified."""
    n = doc.get("normalization") if isinstance(doc, dict) else None
    if not isinstance(n, dict):
        return None
    try:
        c_u = np.asarray(n["center"], dtype=np.float64).reshape(3)
        s_u = float(n["scale"])
    except (KeyError, TypeError, ValueError):
        raise DrlabInputError("'normalization' must have center [x, y, z] and scale") from None
    if not (np.all(np.isfinite(c_u)) and math.isfinite(s_u) and s_u > 0):
        raise DrlabInputError("'normalization' must have a finite centre and a scale > 0")
    c_m, s_m = np.asarray(model_norm.center, np.float64), float(model_norm.scale)
    ratio = s_u / s_m
    shift = float(np.linalg.norm(c_u - c_m) * s_m)  # model radii
    if abs(ratio - 1) <= FRAME_SCALE_TOL and shift <= FRAME_SHIFT_TOL:
        return None
    out = np.eye(4)
    out[:3, :3] *= ratio
    out[:3, 3] = c_m - ratio * c_u
    return out


def map_camera(cam, mapping: np.ndarray):
    """The camera moved by the similarity `mapping` (4x4, uniform scale: the image is the same
    with the scene mapped alike); rotation kept, origin mapped."""
    m = np.array(cam.to_world, dtype=np.float64)
    m[:3, 3] = mapping[:3, :3] @ m[:3, 3] + mapping[:3, 3]
    return cam.with_to_world(m)


def projected_box(cam, points: np.ndarray) -> Optional[tuple]:
    """(x0, y0, x1, y1) pixel bounding box, clipped to the image, of the (N, 3) points in front
    of `cam` (None: none in front or none inside the image)."""
    w2c = np.linalg.inv(np.asarray(cam.to_world, dtype=np.float64))
    z = points @ w2c[2, :3] + w2c[2, 3]
    front = points[z > 1e-6] if not cam.is_orthographic else points
    if len(front) == 0:
        return None
    px = cam.project(front)
    x0, y0 = np.clip(px.min(0), 0, [cam.width, cam.height])
    x1, y1 = np.clip(px.max(0), 0, [cam.width, cam.height])
    if x1 - x0 <= 0 or y1 - y0 <= 0:
        return None
    return float(x0), float(y0), float(x1), float(y1)


def mask_box(fg: np.ndarray) -> Optional[tuple]:
    """(x0, y0, x1, y1) pixel bounding box of a (H, W) bool mask (None: empty)."""
    ys, xs = np.nonzero(fg)
    if len(xs) == 0:
        return None
    return float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)


def box_iou(a: tuple, b: tuple) -> float:
    """IoU of two (x0, y0, x1, y1) boxes."""
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = w * h
    area = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / area if area > 0 else 0.0


def check_in_view(png: str, target, face_model) -> float:
    """Bounding-box IoU of the mean face (projected template) and the target's face pixels;
    raises when either is empty or they do not overlap at all."""
    cam = target.camera
    fg = target.label_map > 0
    tb = mask_box(fg)
    if tb is None:
        left_out = target.valid is not None and bool((target.valid == 0).any())
        raise DrlabInputError(
            f"{png}: no face pixel (every pixel is background 0"
            + (" or an ignored value)" if left_out else ")")
        )
    fb = projected_box(cam, face_model.template.double().numpy())
    hint = (
        "the camera must be in the face model's frame (face ~1.1 units wide at the origin, y up, "
        "+z toward a frontal camera) or a drlab render manifest with its normalization"
    )
    if fb is None:
        raise DrlabInputError(
            f"{png}: the face model is not in view of camera {cam.name!r}; {hint}"
        )
    iou = box_iou(tb, fb)
    ratio = math.sqrt(_area(fb) / _area(tb))
    if not 1 / MAX_SIZE_RATIO <= ratio <= MAX_SIZE_RATIO:
        raise DrlabInputError(
            f"{png}: the face model's image (box {_fmt(fb)}) is {ratio:.3g}x the size of the "
            f"target's face pixels (box {_fmt(tb)}) in camera {cam.name!r}; {hint}"
        )
    if iou <= 0:
        raise DrlabInputError(
            f"{png}: the face model's image (box {_fmt(fb)}) does not overlap the target's face "
            f"pixels (box {_fmt(tb)}) in camera {cam.name!r}; {hint}"
        )
    return iou


def _area(box: tuple) -> float:
    return max(1e-12, (box[2] - box[0]) * (box[3] - box[1]))


def _fmt(box: tuple) -> str:
    return "[" + ", ".join(f"{v:.0f}" for v in box) + "]"


def absent_labels(targets: Sequence, names: Sequence[str]) -> list:
    """Names of the labels with no pixel in any of the targets (`Target.masks` (L, H, W))."""
    present = np.zeros(len(names), bool)
    for t in targets:
        present |= t.masks.flatten(1).sum(1).numpy() > 0
    return [n for n, p in zip(names, present) if not p]


def _split(text) -> list:
    from drlab.scenes.face_segments import split_list

    return split_list(text) if isinstance(text, str) else [str(p) for p in text]


def _read_doc(path: str) -> object:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DrlabInputError(f"{path}: not valid JSON ({exc})") from None


def load_external(
    target_png, target_camera, face_model, warn: bool = True, extra_labels: str = "ignore"
) -> list:
    """Checked targets (`scenes.face_segments.Target`, cameras in the face model's frame) of
    comma-separated label PNGs and camera JSONs; `warn`: emit the warnings (low overlap,
    mapped frame, absent labels); `extra_labels`: what the pixels of classes the model has no
    segment for become (ignore | background; `load_target`). Raises DrlabInputError naming
    the file."""
    from drlab.scenes.face_segments import load_targets

    names = tuple(face_model.label_names)
    pngs, cams = _split(target_png), _split(target_camera)
    for p in pngs:
        check_is_png(Path(p))
    docs = {c: _read_doc(c) for c in cams if Path(c).is_file()}
    for c, doc in docs.items():
        check_view_sizes(Path(c), doc)
    with warnings.catch_warnings():  # load_target's own warnings (extra classes) follow `warn`
        if not warn:
            warnings.simplefilter("ignore")
        targets = load_targets(pngs, cams, label_names=names, extra_labels=extra_labels)
    cam_of = cams if len(cams) == len(pngs) else cams * len(pngs)
    model_norm = model_normalization(face_model)
    msgs = []
    for i, (t, p, c) in enumerate(zip(targets, pngs, cam_of)):
        problem = camera_problem(t.camera)
        if problem:
            raise DrlabInputError(f"{c}: camera {t.camera.name!r}: {problem}")
        try:
            mapping = frame_mapping(docs.get(c), model_norm)
        except DrlabInputError as exc:
            raise DrlabInputError(f"{c}: {exc}") from None
        if mapping is not None:
            t.camera = map_camera(t.camera, mapping)
            if i == 0 or c != cam_of[i - 1]:
                msgs.append(
                    f"{c}: cameras mapped from the mesh's frame (scale x{mapping[0, 0]:.4g}) "
                    "onto the face model's (its normalization identified with the model's)"
                )
        iou = check_in_view(p, t, face_model)
        if iou < LOW_OVERLAP:
            msgs.append(
                f"{p}: the mean face overlaps the target's face pixels little (box IoU "
                f"{iou:.2f}) in camera {t.camera.name!r}: is the camera in the model's frame?"
            )
    missing = absent_labels(targets, names)
    if missing:
        msgs.append(
            f"{target_png}: no pixel of {', '.join(missing)} in any view: the fit pulls "
            "those parts toward nothing and their IoU counts as 0 where the fit draws them"
        )
    if warn:
        for m in msgs:
            warnings.warn(m, stacklevel=2)
    return targets
