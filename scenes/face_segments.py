"""The face-segments scene (NEO-3DF's 3D-to-2D alignment): one camera, per-segment coverage.

    from drlab.scenes.face_segments import FaceSegments, load_target
    scene = FaceSegments()                            # builtin face, 224 px frontal camera
    seg = scene.render(vertices, seed=step)           # (L, H, W) coverage, scene.label_names order
    target = load_target("labels.png", "camera.json") # external target: label PNG + camera JSON

Rendering goes through `drlab.MeshRenderer`'s `segments` pass: one coverage channel
per vertex label (skin, eyebrows, eyes, nose, upper_lip, lower_lip for the builtin face),
occlusion-correct, with projective boundary gradients at silhouettes and at segment borders.
Coordinates are the face model's normalised frame (y up, the face looks toward +z).

Default camera: the seed's 224 x 224 frontal face crop (NEO-3DF feeds 224 px images to its
encoder and renders its segments at that size): on +z at `distance` 3 looking at the origin,
22 degree horizontal field of view (the face from brows to chin fills the frame).

External targets (`load_target`):
- a label PNG: one integer per pixel, single channel (8 or 16 bit; an RGB PNG is accepted only
  when R = G = B). 0 is background; the value k >= 1 is the k-th name of the label list
  (``label_names`` of the camera JSON, else the scene's), unless the JSON gives an explicit
  ``"label_values": {name: int}``. Pixels to leave out of the fit and of its IoU (hair over the
  forehead, a parser's "unknown" 255...) are those of ``"ignore_values": [int, ...]`` and, by
  default (``extra_labels="ignore"``), those of named classes the scene has no segment for
  (hair, neck, cloth: the face's surface may lie under them); ``extra_labels="background"``
  counts them as background instead. A class named background / bg counts as background;
- a camera JSON in the manifest format of `drlab render` (``{"label_names": [...],
  "views": [{"name", "to_world", "fov_deg", "fov_axis", "width", "height"}, ...]}``) or one bare
  view dict. With several views, ``view=`` (name or index) picks one (default: the one named
  "front", or the only one). The PNG size must equal the camera's resolution.
Every problem raises `DrlabInputError` naming the file and what is wrong.
`save_target` writes the same two files (used by `drlab run neo3df` for every case);
`load_targets` reads several views of one face (comma-separated PNGs with one camera JSON each,
or one manifest with a view per PNG).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Optional, Sequence, Union

import numpy as np
import torch

from drlab.framework.errors import DrlabInputError
from drlab.framework.lab.registry import register_scene
from drlab.framework.render.cameras import Camera, look_at

__all__ = [
    "default_camera",
    "FaceSegments",
    "gaussian_blur",
    "masks_to_label_map",
    "label_map_to_masks",
    "Target",
    "load_target",
    "save_target",
    "load_targets",
    "parser_like",
    "segments_rgb",
]


def default_camera(
    res: int = 224,
    distance: float = 3.0,
    fov_deg: float = 22.0,
    target: Sequence[float] = (0.0, 0.0, 0.0),
    elevation_deg: float = 0.0,
    azimuth_deg: float = 0.0,
    name: str = "front",
) -> Camera:
    """Frontal camera at `distance` from `target` (normalised face frame), square `res` px.

    elevation_deg > 0 looks from above, azimuth_deg > 0 from the subject's left (+x)."""
    if not 8 <= int(res) <= 4096:
        raise DrlabInputError(f"face_segments: res {res}: must be between 8 and 4096")
    if not 0.5 < float(fov_deg) < 170:
        raise DrlabInputError(f"face_segments: fov_deg {fov_deg}: must be in (0.5, 170)")
    if float(distance) <= 0:
        raise DrlabInputError(f"face_segments: distance {distance}: must be > 0")
    e, a = math.radians(elevation_deg), math.radians(azimuth_deg)
    t = np.asarray(target, dtype=np.float64)
    origin = t + distance * np.array(
        [math.cos(e) * math.sin(a), math.sin(e), math.cos(e) * math.cos(a)]
    )
    return Camera(name, look_at(origin, t), float(fov_deg), int(res), int(res))


@register_scene("face_segments")
class FaceSegments:
    """Differentiable per-segment coverage of a labelled face mesh through one camera.

    Args:
        face_model: a `framework.face_model.FaceModel` (default: `builtin_face()`).
        camera: a `Camera` (default: `default_camera(res)`).
        res: resolution of the default camera.
        spp: primal samples per pixel.
        boundary: estimator of the segment-boundary gradient, "edge" (sampled silhouette and
            label-border edges) or "projective" (`RenderSettings.boundary`).
        sppp: boundary="projective" only: projective samples per pixel.
    """

    def __init__(
        self,
        face_model=None,
        camera: Optional[Camera] = None,
        res: int = 224,
        spp: int = 4,
        sppp: int = 1,
        boundary: str = "edge",
    ):
        from drlab.framework.render.mesh_renderer import MeshRenderer
        from drlab.framework.render.settings import RenderSettings

        if face_model is None:
            from drlab.framework.faces.builtin import builtin_face

            face_model = builtin_face()
        self.face_model = face_model
        self.camera = camera if camera is not None else default_camera(res)
        self.label_names = tuple(face_model.label_names)
        self.faces = face_model.faces.detach().cpu().numpy()
        self.labels = face_model.labels.detach().cpu().numpy()
        self.settings = RenderSettings(spp=int(spp), boundary=str(boundary), sppp=int(sppp))
        self.renderer = MeshRenderer(
            self.faces,
            int(face_model.n_vertices),
            [self.camera],
            ["segments"],
            labels=self.labels,
            label_names=self.label_names,
            settings=self.settings,
        )

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.camera.height), int(self.camera.width)

    def render(self, vertices: torch.Tensor, seed: int = 0) -> torch.Tensor:
        """(L, H, W) float32 coverage per label (label order `label_names`), differentiable in
        `vertices` (N, 3) through the segment boundaries."""
        seg = self.renderer.render(vertices, seed=int(seed))[0]["segments"]
        return seg.permute(2, 0, 1)


# ----------------------------------------------------------------------------------- 2D helpers
def gaussian_blur(masks: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of (L, H, W) (or (H, W)) images, sigma in pixels (0: identity).
    Zero padding (outside the image is background); differentiable."""
    if sigma <= 0:
        return masks
    x = masks[None] if masks.ndim == 2 else masks
    r = max(1, int(math.ceil(3 * sigma)))
    t = torch.arange(-r, r + 1, dtype=x.dtype, device=x.device)
    k = torch.exp(-0.5 * (t / sigma) ** 2)
    k = k / k.sum()
    L = x.shape[0]
    y = torch.nn.functional.conv2d(
        x[None], k.view(1, 1, 1, -1).expand(L, 1, 1, -1), padding=(0, r), groups=L
    )
    y = torch.nn.functional.conv2d(
        y, k.view(1, 1, -1, 1).expand(L, 1, -1, 1), padding=(r, 0), groups=L
    )
    y = y[0]
    return y[0] if masks.ndim == 2 else y


def border_softness_px(masks: torch.Tensor, max_px: float = 6.0, step_px: float = 0.05) -> float:
    """Softness of the label borders of `masks` (L, H, W): the Gaussian sigma (pixels) that,
    applied to the masks thresholded at 0.5, best reproduces them (least squares over a grid of
    `step_px` up to `max_px`). 0 for a one-hot label map (a parser's argmax); an anti-aliased
    render of `FaceSegments` measures ~0.5 px (its box-filtered border pixels), a render
    blurred by s measures ~sqrt(s^2 + 0.5^2). A fit compares like with like by blurring its
    renders by sqrt(target^2 - render^2) more than the target (see `runs/neo3df/fit.py`).
    ~0.5 s at 224 px with 10 labels (one separable convolution per grid sigma)."""
    x = masks.detach().float()
    if x.ndim != 3:
        raise ValueError(f"border_softness_px: masks must be (L, H, W), got {tuple(x.shape)}")
    if not bool(((x > 1e-3) & (x < 1 - 1e-3)).any()):
        return 0.0
    hard = (x >= 0.5).float()
    grid = np.arange(0.0, max_px + 1e-9, step_px)
    errs = [float(((gaussian_blur(hard, float(s)) - x) ** 2).sum()) for s in grid]
    return float(grid[int(np.argmin(errs))])


def extra_blur_px(target_softness: float, render_softness: float) -> float:
    """Blur sigma (pixels) to add to a render so its borders are as soft as a target's (softness
    from `border_softness_px`; Gaussian variances add). 0 when the target is as sharp or
    sharper."""
    return float(math.sqrt(max(0.0, target_softness**2 - render_softness**2)))


def segments_rgb(masks: torch.Tensor) -> np.ndarray:
    """(L, H, W) coverage -> (H, W, 3) float32 LINEAR RGB picture, one fixed colour per label
    (`imaging.previews.segment_palette`, read as sRGB), for `RunContext.log_image` (whose PNG
    preview then shows the palette colours)."""
    from drlab.framework.imaging.previews import segment_palette
    from drlab.framework.imaging.srgb import srgb_to_linear

    m = torch.as_tensor(masks).detach().float().clamp(0, 1).cpu().numpy()
    rgb = np.einsum("lhw,lc->hwc", m, segment_palette(m.shape[0]))
    return srgb_to_linear(np.clip(rgb, 0, 1)).astype(np.float32)


def masks_to_label_map(masks: torch.Tensor, background: float = 0.5) -> np.ndarray:
    """(L, H, W) coverage -> (H, W) int label map: 0 where the total coverage is below
    `background`, else 1 + the label of largest coverage."""
    m = torch.as_tensor(masks).detach().float().cpu()
    lab = m.argmax(dim=0) + 1
    lab[m.sum(dim=0) < background] = 0
    return lab.numpy().astype(np.int64)


def label_map_to_masks(label_map, n_labels: int) -> torch.Tensor:
    """(H, W) ints (0 background, k + 1 = label k) -> (L, H, W) float32 one-hot masks."""
    lm = torch.as_tensor(np.asarray(label_map, dtype=np.int64))
    return torch.stack([(lm == k + 1).float() for k in range(int(n_labels))])


def parser_like(
    masks: torch.Tensor,
    blur_px: float = 0.0,
    noise: float = 0.0,
    noise_scale_px: float = 3.0,
    generator: Optional[torch.Generator] = None,
    hard: bool = False,
) -> torch.Tensor:
    """Degrade clean coverage (L, H, W) the way a face parser's output differs from the truth.

    blur_px: Gaussian blur (soft probabilities with smooth borders). noise: amplitude of a
    smooth random field (correlation length `noise_scale_px`) added to every label's score and
    to the background's before a per-pixel argmax (boundaries jitter by a pixel or two, thin
    parts get ragged). hard: return one-hot label masks (a parser's argmax) instead of soft ones
    (noise > 0 implies hard)."""
    x = gaussian_blur(masks.float(), blur_px) if blur_px > 0 else masks.float()
    if noise <= 0 and not hard:
        return x.clamp(0, 1)
    scores = torch.cat([(1.0 - x.sum(0, keepdim=True)).clamp(0, 1), x.clamp(0, 1)], dim=0)
    if noise > 0:
        n = torch.randn(scores.shape, generator=generator, dtype=scores.dtype)
        n = gaussian_blur(n, noise_scale_px)
        n = n / n.std().clamp_min(1e-12)
        scores = scores + noise * n
    lab = scores.argmax(dim=0)
    return torch.stack([(lab == k + 1).float() for k in range(masks.shape[0])])


# ----------------------------------------------------------------------------------- targets
@dataclass
class Target:
    """An external target: (L, H, W) one-hot masks in the order of `label_names`, the camera,
    and `valid` (H, W) float 1 / 0: 0 where a pixel is left out (an ignored class; see
    `load_target`), None when every pixel counts. Ignored pixels are 0 in every mask and in
    `label_map`."""

    masks: torch.Tensor
    camera: Camera
    label_names: tuple
    label_map: np.ndarray
    valid: Optional[torch.Tensor] = None


def _read_json(path: Path) -> object:
    if not path.is_file():
        raise DrlabInputError(f"{path}: camera JSON not found")
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DrlabInputError(f"{path}: not valid JSON ({exc})") from None


def _whole(v) -> int:
    """An integer JSON value (3 or 3.0); a ValueError for 1.7 or true, which int() truncates."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or float(v) != int(v):
        raise ValueError(v)
    return int(v)


def _view_of_image(views: list, names: list, png: Optional[Path]) -> Optional[int]:
    """The index of the manifest view a label PNG belongs to: the view named as the PNG's stem
    (`orbit01.png` -> `orbit01`), or the one whose `files` list a file of that stem; None if
    no view or several match."""
    if png is None:
        return None
    stem = png.stem
    hits = [i for i, n in enumerate(names) if n == stem]
    if not hits:
        files = [v.get("files") if isinstance(v.get("files"), dict) else {} for v in views]
        named = [[Path(str(x)).stem for x in f.values()] for f in files]
        hits = [i for i, stems in enumerate(named) if stem in stems]
    return hits[0] if len(hits) == 1 else None


def _views_by_name(views: list, pngs: Sequence[str]) -> list:
    """The manifest view index of each label PNG: by name (`_view_of_image`) when every PNG
    names a different view, else the manifest's order. Why: `orbit01.png,orbit00.png` had been
    fitted through cameras orbit00 and orbit01 in that order (mIoU 0.48 against 0.78, reported
    under the wrong view names), while one PNG alone finds its view by name."""
    dicts = [v if isinstance(v, dict) else {} for v in views]
    names = [v.get("name") for v in dicts]
    found = [_view_of_image(dicts, names, Path(p)) for p in pngs]
    if None not in found and len(set(found)) == len(found):
        return found
    return list(range(len(pngs)))


def _pick_view(
    doc: object, path: Path, view: Union[str, int, None], png: Optional[Path] = None
) -> dict:
    if not isinstance(doc, dict):
        raise DrlabInputError(
            f"{path}: expected a JSON object (a drlab render manifest or one view)"
        )
    if "views" not in doc:
        if "to_world" in doc:
            return doc
        raise DrlabInputError(
            f"{path}: no 'views' list and no 'to_world' (not a drlab render manifest)"
        )
    views = doc["views"]
    if not isinstance(views, list) or not views or not all(isinstance(v, dict) for v in views):
        raise DrlabInputError(f"{path}: 'views' must be a non-empty list of camera objects")
    names = [str(v.get("name", i)) for i, v in enumerate(views)]
    if view is None:
        if len(views) == 1:
            return views[0]
        found = _view_of_image(views, names, png)
        if found is not None:
            return views[found]
        if "front" in names:
            return views[names.index("front")]
        raise DrlabInputError(
            f"{path}: {len(views)} views ({', '.join(names)}) and none is named after "
            f"{png.name if png is not None else 'the label PNG'} or 'front': name the PNG "
            "after its view (e.g. <view>.png), or give a camera JSON of that one view (one "
            "entry of 'views'), or one PNG per view"
        )
    if isinstance(view, int) or (isinstance(view, str) and view.isdigit() and view not in names):
        i = int(view)
        if not 0 <= i < len(views):
            raise DrlabInputError(f"{path}: view index {i} out of range (0..{len(views) - 1})")
        return views[i]
    if view not in names:
        raise DrlabInputError(f"{path}: no view named {view!r} (views: {', '.join(names)})")
    return views[names.index(view)]


def _read_label_png(path: Path) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    if not path.is_file():
        raise DrlabInputError(f"{path}: label PNG not found")
    try:
        with Image.open(path) as im:
            im.load()
            mode = im.mode
            a = np.asarray(im)
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise DrlabInputError(f"{path}: cannot read the label PNG ({exc})") from None
    if mode == "P":  # palette image: the indices are the labels
        pass
    elif a.ndim == 3:
        if a.shape[2] == 4:
            a = a[..., :3]
        if a.shape[2] >= 3 and not (
            (a[..., 0] == a[..., 1]).all() and (a[..., 1] == a[..., 2]).all()
        ):
            raise DrlabInputError(
                f"{path}: the label PNG must have one integer per pixel (a single "
                f"channel); this one is colour ({mode})"
            )
        a = a[..., 0]
    elif mode not in ("L", "I", "I;16", "I;16B", "I;16L", "1"):
        raise DrlabInputError(f"{path}: unsupported PNG mode {mode} for a label map")
    if a.ndim != 2 or a.size == 0:
        raise DrlabInputError(f"{path}: the label PNG must be a 2D image, got shape {a.shape}")
    return a.astype(np.int64)


def load_target(
    label_png,
    camera_json,
    label_names: Optional[Sequence[str]] = None,
    view: Union[str, int, None] = None,
    label_values: Optional[Mapping[str, int]] = None,
    extra_labels: str = "ignore",
) -> Target:
    """Read an external target: label PNG + camera JSON (manifest format; see module docstring).

    label_names: the labels wanted, in the order of the returned masks (default: the builtin
    face's). The PNG's integers map to names through `label_values` (argument, else the JSON's
    ``label_values``, else 1 + the index in the JSON's ``label_names``, else 1 + the index in
    `label_names`). Pixels of the JSON's ``ignore_values`` and (``extra_labels="ignore"``) of
    named classes that are not in `label_names` are left out (`Target.valid` 0; a warning
    names the classes); ``extra_labels="background"`` makes the latter background. Raises
    DrlabInputError on a missing/corrupt file, a bad camera, a size mismatch, a value with no
    label or a wanted label the file does not define."""
    if extra_labels not in ("ignore", "background"):
        raise DrlabInputError(f"extra_labels={extra_labels!r}: use ignore or background")
    png, cj = Path(label_png), Path(camera_json)
    doc = _read_json(cj)
    vd = _pick_view(doc, cj, view, png)
    try:
        cam = Camera.from_dict(vd)
    except (ValueError, TypeError) as exc:
        raise DrlabInputError(f"{cj}: bad camera: {exc}") from None
    if (
        cam.width < 1
        or cam.height < 1
        or not 0 < cam.fov_deg < 180
        or cam.fov_axis not in ("x", "y")
    ):
        raise DrlabInputError(
            f"{cj}: bad camera: need width, height >= 1, 0 < fov_deg < 180, fov_axis x|y"
        )
    if label_names is None:
        from drlab.framework.faces.model import LABEL_NAMES

        label_names = LABEL_NAMES
    label_names = tuple(label_names)
    if label_values is None and isinstance(doc, dict) and isinstance(doc.get("label_values"), dict):
        label_values = doc["label_values"]
    if label_values is None:
        file_names = doc.get("label_names") if isinstance(doc, dict) else None
        if file_names:
            if not isinstance(file_names, list) or not all(isinstance(n, str) for n in file_names):
                raise DrlabInputError(f"{cj}: 'label_names' must be a list of strings")
            label_values = {n: i + 1 for i, n in enumerate(file_names)}
        else:
            label_values = {n: i + 1 for i, n in enumerate(label_names)}
    try:
        label_values = {str(k): _whole(v) for k, v in dict(label_values).items()}
    except (TypeError, ValueError):
        raise DrlabInputError(f"{cj}: 'label_values' must map names to integers") from None
    # a parser's class table lists its background as 0: taken (it is what 0 means anyway)
    label_values = {
        k: v for k, v in label_values.items() if not (v == 0 and k.lower() in BACKGROUND_NAMES)
    }
    bad_zero = sorted(k for k, v in label_values.items() if v <= 0)
    if bad_zero:
        raise DrlabInputError(
            f"{cj}: label value of {bad_zero[0]!r} must be >= 1 (0 is the background; only a "
            f"class named {'/'.join(BACKGROUND_NAMES)} may be 0)"
        )
    missing = [n for n in label_names if n not in label_values]
    if missing:
        raise DrlabInputError(
            f"{cj}: no label value for {', '.join(missing)} "
            f"(defined: {', '.join(label_values) or 'none'})"
        )
    for n in label_names:  # a parser with one class for two segments cannot tell them apart
        twin = [m for m, v in label_values.items() if m != n and v == label_values[n]]
        if twin:
            raise DrlabInputError(
                f"{cj}: {n!r} and {twin[0]!r} share the label value {label_values[n]}: each "
                "segment needs a value of its own (measured: both lips on one value fitted "
                "them to IoU 0.42 / 0.54)"
            )
    ignore_values = _ignore_values(doc, cj, label_values, label_names)
    lm = _read_label_png(png)
    if lm.shape != (cam.height, cam.width):
        raise DrlabInputError(
            f"{png}: size {lm.shape[1]}x{lm.shape[0]} does not match the camera "
            f"{cam.width}x{cam.height} of {cj}"
        )
    known = set(label_values.values()) | {0} | set(ignore_values)
    bad = sorted(set(np.unique(lm).tolist()) - known)
    if bad:
        raise DrlabInputError(
            f"{png}: pixel value(s) {bad[:8]} are no label (background 0, labels "
            f"{sorted(label_values.values())})"
        )
    extra = {
        m: v
        for m, v in label_values.items()
        if m not in label_names
        and m.lower() not in BACKGROUND_NAMES
        and v not in ignore_values
        and bool((lm == v).any())
    }
    if extra:
        import warnings

        if extra_labels == "ignore":
            fate = (
                "their pixels are left out of the fit and its IoU (the face's surface may lie "
                "under them; extra_labels=background counts them as background)"
            )
        else:
            fate = (
                "their pixels count as background, where the face's own surface may be (a fit "
                "and its IoU read them as misses)"
            )
        warnings.warn(
            f"{png}: label(s) "
            + ", ".join(f"{m!r} (value {v}, {int((lm == v).sum())} px)" for m, v in extra.items())
            + f" are not segments of the scene ({', '.join(label_names)}): {fate}",
            stacklevel=2,
        )
    left_out = set(ignore_values) | (set(extra.values()) if extra_labels == "ignore" else set())
    masks = torch.stack([torch.from_numpy(lm == label_values[n]).float() for n in label_names])
    remapped = np.zeros_like(lm)
    for k, n in enumerate(label_names):
        remapped[lm == label_values[n]] = k + 1
    valid = None
    out = np.isin(lm, sorted(left_out)) if left_out else None
    if out is not None and out.any():
        if out.all():
            raise DrlabInputError(f"{png}: every pixel is an ignored class; nothing to fit")
        valid = torch.from_numpy(~out).float()
    return Target(masks=masks, camera=cam, label_names=label_names, label_map=remapped, valid=valid)


#: class names that mean "no object" when a label file names them (they stay background)
BACKGROUND_NAMES = ("background", "bg", "none", "void")


def _ignore_values(
    doc: object, path: Path, label_values: Mapping[str, int], label_names: Sequence[str]
) -> tuple:
    """The camera JSON's ``ignore_values`` (ints >= 1, none of them a wanted segment's value)."""
    raw = doc.get("ignore_values", []) if isinstance(doc, dict) else []
    if not isinstance(raw, list) or not all(
        isinstance(v, int) and not isinstance(v, bool) for v in raw
    ):
        raise DrlabInputError(f"{path}: 'ignore_values' must be a list of integers")
    if any(v <= 0 for v in raw):
        raise DrlabInputError(f"{path}: 'ignore_values' must be >= 1 (0 is the background)")
    clash = [n for n in label_names if label_values[n] in raw]
    if clash:
        raise DrlabInputError(
            f"{path}: 'ignore_values' holds the value {label_values[clash[0]]} of the segment "
            f"{clash[0]!r}"
        )
    return tuple(raw)


#: the label value `save_target` gives left-out pixels (the camera JSON lists it in ignore_values)
IGNORE_VALUE = 255


def save_target(
    label_png,
    camera_json,
    masks: torch.Tensor,
    camera: Camera,
    label_names: Sequence[str],
    valid: Optional[torch.Tensor] = None,
) -> None:
    """Write (L, H, W) masks as a label PNG (0 background, k + 1 = label k; 8 bit) and the camera
    as a one-view manifest, readable by `load_target`. `valid` (H, W) (None: all pixels count):
    pixels where it is 0 get IGNORE_VALUE, listed in the JSON's ``ignore_values``. Both writes
    are atomic."""
    from drlab.framework.atomic import atomic_write_text
    from drlab.framework.imaging.files import write_png

    lm = masks_to_label_map(masks)
    if lm.max() >= IGNORE_VALUE:
        raise DrlabInputError(f"save_target: {IGNORE_VALUE} labels or more")
    doc = {"label_names": list(label_names), "views": [{**camera.as_dict(), "level": camera.level}]}
    if valid is not None and bool((valid < 0.5).any()):
        lm = np.where((valid < 0.5).numpy(), IGNORE_VALUE, lm)
        doc["ignore_values"] = [IGNORE_VALUE]
    write_png(label_png, lm.astype(np.uint8))
    atomic_write_text(camera_json, json.dumps(doc, indent=2))


def split_list(text: str) -> list[str]:
    """``"a.png, b.png"`` -> ``["a.png", "b.png"]`` (comma-separated paths; empty items dropped)."""
    return [t.strip() for t in str(text).split(",") if t.strip()]


def load_targets(
    label_pngs: Union[str, Sequence],
    camera_jsons: Union[str, Sequence],
    label_names: Optional[Sequence[str]] = None,
    extra_labels: str = "ignore",
) -> list[Target]:
    """Several views of one face: label PNGs with their cameras (e.g. a front and a side view).

    `label_pngs` / `camera_jsons`: lists of paths or comma-separated strings. Either one camera
    JSON per PNG (in the same order), or ONE camera JSON (a manifest) holding one view per PNG:
    each PNG takes the view its file name names (`orbit01.png` -> view `orbit01`) when every
    PNG names a different one, else the manifest's order. Each view is read by `load_target`
    (`extra_labels` passed on); raises DrlabInputError for a count mismatch or any file
    problem."""

    def paths(x):  # a comma-separated string, one path, or a list of paths
        if isinstance(x, str):
            return split_list(x)
        return [str(x)] if isinstance(x, os.PathLike) else [str(p) for p in x]

    pngs, cams = paths(label_pngs), paths(camera_jsons)
    if not pngs:
        raise DrlabInputError("target_png: no label PNG given")
    if len(cams) == len(pngs):
        return [
            load_target(p, c, label_names=label_names, extra_labels=extra_labels)
            for p, c in zip(pngs, cams)
        ]
    if len(cams) == 1:
        doc = _read_json(Path(cams[0]))
        views = doc.get("views") if isinstance(doc, dict) else None
        if isinstance(views, list) and len(views) == len(pngs):
            return [
                load_target(p, cams[0], label_names=label_names, view=i, extra_labels=extra_labels)
                for p, i in zip(pngs, _views_by_name(views, pngs))
            ]
        n = len(views) if isinstance(views, list) else 1
        raise DrlabInputError(
            f"{cams[0]}: {len(pngs)} label PNGs need {len(pngs)} views in the camera JSON "
            f"(it has {n}) or one camera JSON per PNG"
        )
    raise DrlabInputError(
        f"target_camera: {len(cams)} camera JSONs for {len(pngs)} label PNGs (give one per PNG, "
        "or one manifest with a view per PNG)"
    )
