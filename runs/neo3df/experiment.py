"""NEO-3DF 3D-to-2D segment alignment when nobody tells the fit who the person is: identity
coefficients, expression and the 10 part offsets recovered together from segment masks.

``drlab run neo3df [key=value ...] --out DIR`` (``quick=true``: a smoke run for tests/sweeps).

Per case (deterministic from ``seed`` and the case index; ``target_kinds`` cycle):
1. a ground-truth face. The model's OWN faces (kinds ``clean``, ``blur``, ``noise``): an identity
   ``beta`` ~ N(0, identity_scale^2) of the face model, a mild expression (``target_expression``)
   and per-part offsets along y and z of eyebrows, eyes, nose, upper lip and lower lip (the 10
   numbers of the seed's offset regressor), blended into the face by the differentiable ARAP
   with the cotangent Laplacian (`runs.neo3df.part_blend.PartBlend`). Faces OUTSIDE the model's
   span (kind ``edited``): such a face further edited by ARAP handle moves no coefficient or
   offset reproduces (left-right asymmetries: `runs.neo3df.cases.edit_out_of_span`; made on
   the parts' own handles, which stage 4's local field spans). Faces OUTSIDE the model's family
   (kind ``warped``): such a face under a smooth random 3D warp made with none of the fit's
   parts (`runs.neo3df.cases.warp_out_of_family`);
2. its target per view (``views``: the front camera, optionally a side one): the rendered
   segment coverage as is (``clean``, ``edited``), Gaussian-blurred (``blur``: a parser's soft
   probabilities) or blurred + smooth label noise + argmax (``noise``: a parser's hard label map
   with ragged borders);
3. the start: the MEAN face (beta = 0, neutral expression, zero offsets) -- identity unknown;
4. the fit (`runs.neo3df.fit.JointFit`): Adam on the normalised identity, expression and offsets
   minimising the registered ``losses`` (soft IoU; ``joint_losses``, fuzzy IoU, in stages 3-4)
   between the rendered segments (``scene``: `scenes.face_segments.FaceSegments`, edge-sampled
   boundary gradients) and the target, both Gaussian-blurred (the renders by as much more as
   the target's own borders are softer: ``match_target_blur``), plus Gaussian priors; staged:
   (1) identity alone on the coarse, strongly blurred target, (2) the parts (and expression)
   with the identity fixed (optionally from several starts, the best kept), (3) everything at
   full resolution with sharp edges, the priors' weights letting go to ``prior_joint[1]`` of
   theirs (they lead the fit into the basin, then would only shrink the answer), (4) a smooth
   local field on the parts' ARAP handles alone (`PartBlend.local_basis`: what the model's
   span cannot express, e.g. asymmetries; the ``*_model`` metrics are the fit before it). The
   ARAP blend uses the combinatorial Laplacian while fitting and the cotangent one for the
   final result, as in the seed;
5. evaluation: hard IoU per segment (and the mean) of the final render against the clean
   ground-truth segments, averaged over the views that show the segment in either mask (``iou_*``,
   null for a segment no view shows; the ``miou_*`` over the segments some view shows; per view
   in ``iou_after_views``; ``*_heldout_view``: the same from a camera no fit saw, the fitted
   face against the true face, for the built-in cases;
   ``*_vs_target``: against what the fit saw); for the model's own faces also the errors of
   what was recovered: identity (RMS over the coefficients, and RMS vertex distance of the
   identity shape over the face's front half), expression, offsets (RMS over the 10 numbers and
   per axis; model units, the face is ~1.1 wide) and the parts' placement (``part_y_error``,
   ``part_z_error``: RMS over the 5 parts of the mean y / z displacement of the part's vertices,
   fitted face minus the truth). The placement is what the views observe; the offsets are its
   split into identity and offset, which the data determine only weakly in depth (identity
   components move the inner face in z too: a fit can place every part at the right depth
   with the identity and the offsets wrong by opposite amounts).

Outputs (all through `RunContext` or atomic writes): ``images/caseNN/`` with the UMI maps
(union minus intersection vs the ground truth, IoU printed, NEO-3DF Fig. 3) ``umi_before``,
``umi_after``, segment pictures ``render_{gt,target,before,after}`` (EXR + PNG each; other views
get a ``_VIEW`` suffix), ``after_segments.exr`` (coverage per label), the fitted face
``fitted.obj`` (with its pose and local field; the model's frame and vertex order) and, for the
built-in cases, the true face ``truth.obj``, the target as a label PNG +
camera JSON (``target_labels.png``, ``camera.json``; ``..._side``: the external-target format of
`scenes.face_segments.load_target`), ``result.json``; ``metrics.jsonl`` (one record per step); the
summary (means over cases, per target kind and per family: ``own`` = clean, ``degraded`` = blur +
noise, ``out_of_span`` = edited, ``out_of_family`` = warped).

External target: ``target_png=FILE[,FILE...] target_camera=FILE.json[,FILE.json...]`` fits one
case to that label map (or several views of one face) from the mean face; IoU is measured
against the given target (no ground truth for identity or offsets). A label PNG holds one id
per pixel (8/16-bit grey, R = G = B, or palette indices): 0 background, k = the k-th name of
the camera JSON's ``label_names`` (else skin, eyebrows, eyes, nose, upper_lip, lower_lip).
Pixels of classes the model has no segment for (hair, neck...) and of the JSON's
``ignore_values`` are left out of the fit and of the IoU (``extra_labels``). A
camera JSON is a `drlab render` manifest or one of its views (to_world, fov_deg, fov_axis,
width, height). `runs.neo3df.targets.load_external` checks them before the run directory
exists (a PNG, 16..4096 px, an orthonormal rotation, the face model in view), maps a
manifest's cameras of a head in other units / elsewhere onto the model (its
``normalization``), and the fit adds a similarity pose (``fit_pose``) for a turned head.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import Dict, List

import numpy as np
import torch

from drlab.framework.errors import ConfigError
from drlab.framework.lab.experiment import RunContext, experiment
from drlab.framework.render.settings import BOUNDARIES

#: target kinds and the family each belongs to
TARGET_KINDS = {
    "clean": "own",
    "blur": "degraded",
    "noise": "degraded",
    "edited": "out_of_span",
    "warped": "out_of_family",
}
#: camera names of the default cases
VIEW_NAMES = ("front", "side")


@dataclass
class Neo3dfConfig:
    seed: int = 0  # cases are drawn from it; 0 (the default) is the held-out set, tuning used 1, 2
    quick: bool = False  # smoke run: 2 cases, a few steps per stage, 96 px, no coarse level
    cases: int = 10  # number of cases (target kinds cycle through `target_kinds`)
    target_kinds: List[str] = field(
        default_factory=lambda: ["clean", "blur", "noise", "edited", "warped"]
    )
    """kinds of target, cycled over the cases: clean, blur, noise (the model's own faces, as is /
    blurred / parser-noised: the targets come from the very model the fit optimises, a
    self-consistency check), edited (outside the model's span, by ARAP moves of the parts' own
    handles, which the local field of stage 4 spans) and warped (outside the model's family: a
    smooth random 3D warp made with none of the fit's parts, `cases.warp_out_of_family`)"""
    views: List[str] = field(default_factory=lambda: ["front"])
    """cameras of the default cases: front (the seed's 224 px frontal view) and/or side (the
    same camera turned by side_azimuth_deg about the face, toward the subject's left)"""
    side_azimuth_deg: float = 60.0  # azimuth of the `side` view (degrees; 90 = profile)
    side_target_z: float = 0.55  # the side view aims at (0, 0, this): the parts' depth
    scene: str = "face_segments"  # registered scene: scene(face_model, camera, spp=, sppp=)
    losses: Dict[str, float] = field(default_factory=lambda: {"soft_iou": 1.0})
    """data terms {registered loss: weight}, each called fn(pred, target) on the blurred (L, H, W)
    segments of a view, averaged over the views"""
    joint_losses: Dict[str, float] = field(default_factory=lambda: {"fuzzy_iou": 1.0})
    """data terms of stages 3-4 (`joint_losses: {}` in a config file: `losses` throughout; on the
    command line an override adds to the dict, e.g. joint_losses.fuzzy_iou=0
    joint_losses.soft_iou=1). fuzzy_iou (1 - sum min / sum max) is
    0 exactly where the blurred render equals the blurred target, which the product soft IoU
    is not for soft masks; with `match_target_blur` that point is the true face for blurred
    targets too (tuning seeds 1 / 2, two views: part depth error 0.00136 / 0.00124 with soft
    IoU throughout -> 0.00114 / 0.00083, mIoU 0.947 / 0.948 -> 0.951 / 0.952; matching the
    blur without fuzzy_iou made blurred targets worse, 0.0010 -> 0.0014)"""
    identity_steps: int = 30  # Adam steps of stage 1: identity alone, coarse, strongly blurred
    parts_steps: int = 30  # stage 2: offsets (+ expression), identity fixed, coarse
    joint_steps: int = 120
    """stage 3: identity + offsets (+ expression), full resolution; 40 steps left the offsets
    unconverged (tuning seeds 1-2, two views: y error 0.0052 / 0.0043 at 40, 0.0028 / 0.0030 at
    120, 200 gives no more)"""
    local_steps: int = 30
    """stage 4: the local part field alone (identity, expression, offsets fixed), full resolution
    (0: off; the summary's *_model numbers are the fit before it)"""
    local_centres: int = 4  # local field: Gaussian centres per part (PartBlend.local_basis)
    local_width: float = 1.0  # ... their sigma as a multiple of the centre spacing
    local_scale: float = 0.01  # normalisation of the local coefficients (model units)
    local_prior: float = 1e-3  # weight of 0.5 w |local / local_scale|^2
    starts: int = 1  # multi-start: stage 2 (the parts) runs from this many starts, the best kept
    start_offsets: float = 0.5  # offsets of the extra starts (y of every part, offset_scale units)
    lr: float = 0.1  # Adam lr in normalised units (beta/identity_scale, offsets/offset_scale, ...)
    lr_end: float = 0.1  # final lr of every stage as a fraction of lr (cosine decay)
    blur_identity: List[float] = field(default_factory=lambda: [4.0, 2.0])
    """loss blur sigma of stage 1 at its start and end (pixels of a 224 px view)"""
    blur_parts: List[float] = field(default_factory=lambda: [3.0, 1.0])  # ... of stage 2
    blur_joint: List[float] = field(default_factory=lambda: [1.0, 0.5])  # ... of stage 3
    blur_local: List[float] = field(default_factory=lambda: [1.0, 0.5])  # ... of stage 4
    blur_frac: float = 0.7  # the blur reaches its end value at this fraction of a stage
    match_target_blur: bool = True
    """blur the renders by as much as each target view's borders are softer than a render's
    (`scenes.face_segments.border_softness_px`, measured on the target itself: ~1.5 px for the
    `blur` targets, 0 for one-hot label maps), on top of the stage's loss blur"""
    prior_joint: List[float] = field(default_factory=lambda: [1.0, 0.1])
    """factor on the priors' weights at the start and end of stage 3 (geometric, over
    blur_frac of it; stages 1-2 keep 1). The priors lead the fit from the mean face into the
    right basin, but at the optimum they cost shrinkage: started AT the ground truth, the fit
    drifted to the same z error as from the mean face (tuning seed 1, two views: 0.0063), and
    without priors it stayed at 0.0036 (clean targets 0.0011). Letting go of them in stage 3
    (tuning seeds 1 / 2, two views: z 0.0064 / 0.0073 at [1, 1] -> 0.0053 / 0.0064 at [1, 0.1],
    0.0058 (seed 1) at [1, 0.01]; front only, seed 1: 0.0165 -> 0.0145)"""
    identity_prior: float = 1e-3  # weight w of the prior 0.5 w |beta / identity_scale|^2
    offset_prior: float = 1e-3  # weight of 0.5 w |offsets / offset_scale|^2 (z is barely seen)
    expression_prior: float = 1e-3  # weight of 0.5 w |psi / expression_scale|^2
    expression: List[str] = field(default_factory=list)
    """expression components the fit recovers (e.g. [jaw_open, smile, eye_close, brow_raise];
    empty: the expression stays neutral)"""
    target_expression: float = 0.0
    """scale of the targets' expression: jaw_open, smile, eye_close, brow_raise ~ |N(0, s^2)|
    (0: neutral targets)"""
    expression_scale: float = 0.3  # normalisation (and prior sigma) of the fitted psi
    offset_scale: float = 0.03  # normalisation of the fitted offsets (model units)
    res: int = 224  # the seed's 224 px frontal view
    coarse_res: int = 112  # resolution of stages 1-2 (0: full resolution throughout)
    fov_deg: float = 22.0  # horizontal field of view of the default cameras (degrees)
    distance: float = 3.0  # camera distance from the origin (model units)
    elevation_deg: float = 0.0  # camera elevation (degrees, > 0 looks from above)
    spp: int = 2  # primal samples per pixel while fitting
    boundary: str = "edge"  # segment-boundary gradient: edge (sampled edges) or projective
    sppp: int = 1  # boundary=projective only: projective samples per pixel
    eval_spp: int = 16  # ground truth / evaluation renders
    identity_scale: float = 0.7  # targets' beta ~ N(0, identity_scale^2); also the prior sigma
    offset_max_y: float = 0.035  # targets' |offset| in [offset_min_frac, 1] * max (model units)
    offset_max_z: float = 0.03  # ... along z
    offset_min_frac: float = 0.4  # smallest |offset| as a fraction of the max
    reach: float = 0.6  # y offsets also <= reach * the part's height (reachable)
    anchor_radius: float = 0.25  # skin this far from every part stays put (0: all skin free)
    arap_iters: int = 2  # ARAP rotation re-estimations (iters + 1 solves)
    edit_strength: float = 1.0  # scale of the `edited` targets' asymmetric edits
    warp_strength: float = 1.0  # scale of the `warped` targets' displacements and width change
    heldout_view: bool = True
    """also score every built-in case from a camera no fit saw (`heldout_azimuth_deg`,
    `heldout_elevation_deg`, `heldout_res`): the fitted face against the ground-truth face, so
    a 3D answer that only matches the fitted views' outlines shows (``*_heldout_view``)"""
    heldout_azimuth_deg: float = -35.0  # the held-out camera's azimuth (toward the subject's right)
    heldout_elevation_deg: float = 15.0  # ... its elevation (degrees above elevation_deg)
    heldout_res: int = 160  # ... and its resolution (px, square)
    target_blur_px: float = 1.5  # blur of the `blur` and `noise` targets (pixels at 224)
    target_noise: float = 0.2  # amplitude of the `noise` targets' label noise
    target_png: str = ""  # external target: label PNG(s), comma-separated for several views
    target_camera: str = ""  # ... and camera JSON(s) (one per PNG, or one manifest)
    extra_labels: str = "ignore"
    """external targets only: pixels of a class the face model has no segment for (hair, neck,
    cloth in the camera JSON's label_names / label_values) are left out of the fit and of its
    IoU (ignore), or count as background (background: hair over the forehead then reads as
    'no face there'). The JSON's ignore_values are always left out"""
    fit_pose: bool = True
    """external targets only: also fit a similarity pose of the face (rotation about the
    model's centre, translation, scale; stages 1 and 3), since a user's head is seldom exactly
    where the camera JSON's frame puts the model (the built-in cases' cameras are exact)"""
    pose_prior: float = 1e-3  # weight of 0.5 w |pose / (0.1 rad, 0.05, 0.05)|^2
    pose_starts_deg: List[float] = field(
        default_factory=lambda: [0.0, -15.0, 15.0, -30.0, 30.0, -45.0, 45.0]
    )
    """with fit_pose: the turns (degrees about the model's vertical axis) the pose may start
    from; the one whose first render matches the target best is taken (`JointFit.
    choose_start_pose`). From 0 alone a head turned 30 degrees was fitted turned the other way"""
    torch_threads: int = 1
    """torch intra-op threads during the run (the fit's tensors are small; more threads cost
    more than they give on a busy machine); 0 keeps the backend's setting"""

    def __post_init__(self):
        _validate(self)


#: a fit whose final mIoU against its own target is below this warns: turned 30 degrees, a
#: head fitted to the opposite turn (0.30, nose and lips 0); fits that work reach 0.7-0.97
FAILED_FIT_MIOU = 0.5


def _default(key: str):
    """The `Neo3dfConfig` default of field `key`."""
    f = next(f for f in fields(Neo3dfConfig) if f.name == key)
    return f.default_factory() if f.default_factory is not MISSING else f.default


def _bad(key: str, value, problem: str) -> ConfigError:
    if isinstance(value, (list, tuple)):
        value = "[" + ",".join(str(v) for v in value) + "]"
    return ConfigError(f"{key}={value}: {problem}")


def _validate(cfg: Neo3dfConfig) -> None:
    """Every value checked when the config is built (ConfigError "KEY=VALUE: problem")."""
    bad = [k for k in cfg.target_kinds if k not in TARGET_KINDS]
    if bad or not cfg.target_kinds:
        raise _bad("target_kinds", cfg.target_kinds, f"use {', '.join(TARGET_KINDS)}")
    badv = [v for v in cfg.views if v not in VIEW_NAMES]
    if badv or not cfg.views or len(set(cfg.views)) != len(cfg.views):
        raise _bad("views", cfg.views, f"distinct names from {', '.join(VIEW_NAMES)}")
    if cfg.boundary not in BOUNDARIES:
        raise _bad("boundary", cfg.boundary, f"use {' or '.join(BOUNDARIES)}")
    for key in ("cases", "res", "eval_spp", "spp", "sppp", "heldout_res"):
        if getattr(cfg, key) < 1:
            raise _bad(key, getattr(cfg, key), "must be >= 1")
    for key in ("identity_steps", "parts_steps", "joint_steps", "local_steps", "arap_iters"):
        if getattr(cfg, key) < 0:
            raise _bad(key, getattr(cfg, key), "must be >= 0")
    if cfg.identity_steps + cfg.parts_steps + cfg.joint_steps + cfg.local_steps < 1:
        raise _bad("joint_steps", cfg.joint_steps, "no fitting steps at all")
    if cfg.starts < 1:
        raise _bad("starts", cfg.starts, "must be >= 1")
    turns = list(cfg.pose_starts_deg)
    if not turns or not all(
        isinstance(t, (int, float)) and not isinstance(t, bool) and -90 <= t <= 90 for t in turns
    ):
        raise _bad("pose_starts_deg", turns, "must be a non-empty list of numbers in [-90, 90]")
    if not 8 <= cfg.res <= 4096:
        raise _bad("res", cfg.res, "must be between 8 and 4096")
    # (with target_png the resolution is the PNG's, and a coarse_res at or above it fits at
    # full resolution throughout)
    top = 4096 if cfg.target_png else cfg.res
    if cfg.coarse_res and not 8 <= cfg.coarse_res <= top:
        raise _bad("coarse_res", cfg.coarse_res, f"must be 0 or between 8 and res ({top})")
    for key in (
        "lr",
        "identity_scale",
        "expression_scale",
        "offset_scale",
        "local_scale",
        "local_width",
        "distance",
    ):
        v = getattr(cfg, key)
        if not (math.isfinite(v) and v > 0):
            raise _bad(key, v, "must be > 0")
    for key in (
        "identity_prior",
        "offset_prior",
        "expression_prior",
        "target_expression",
        "edit_strength",
        "warp_strength",
        "target_blur_px",
        "target_noise",
        "offset_max_y",
        "offset_max_z",
        "anchor_radius",
        "start_offsets",
        "local_prior",
        "pose_prior",
    ):
        v = getattr(cfg, key)
        if not (math.isfinite(v) and v >= 0):
            raise _bad(key, v, "must be >= 0")
    for key in ("lr_end", "blur_frac", "offset_min_frac", "reach"):
        v = getattr(cfg, key)
        if not (math.isfinite(v) and 0 <= v <= 1):
            raise _bad(key, v, "must be in [0, 1]")
    if cfg.local_centres < 1:
        raise _bad("local_centres", cfg.local_centres, "must be >= 1")
    for key in ("blur_identity", "blur_parts", "blur_joint", "blur_local"):
        v = list(getattr(cfg, key))
        if len(v) != 2 or not all(math.isfinite(x) and x >= 0 for x in v):
            raise _bad(key, v, "must be [start, end] with values >= 0 (pixels at 224)")
    pj = list(cfg.prior_joint)
    if len(pj) != 2 or not all(math.isfinite(x) and x > 0 for x in pj):
        raise _bad("prior_joint", pj, "must be [start, end] with factors > 0")
    if not 0.5 < cfg.fov_deg < 170:
        raise _bad("fov_deg", cfg.fov_deg, "must be in (0.5, 170)")
    if not -89 <= cfg.elevation_deg <= 89:
        raise _bad("elevation_deg", cfg.elevation_deg, "must be in [-89, 89]")
    if not -180 <= cfg.side_azimuth_deg <= 180:
        raise _bad("side_azimuth_deg", cfg.side_azimuth_deg, "must be in [-180, 180]")
    if not -180 <= cfg.heldout_azimuth_deg <= 180:
        raise _bad("heldout_azimuth_deg", cfg.heldout_azimuth_deg, "must be in [-180, 180]")
    if not -89 <= cfg.elevation_deg + cfg.heldout_elevation_deg <= 89:
        raise _bad(
            "heldout_elevation_deg",
            cfg.heldout_elevation_deg,
            "elevation_deg + heldout_elevation_deg must be in [-89, 89]",
        )
    if not 8 <= cfg.heldout_res <= 4096:
        raise _bad("heldout_res", cfg.heldout_res, "must be between 8 and 4096")
    if cfg.torch_threads < 0:
        raise _bad("torch_threads", cfg.torch_threads, "must be >= 0")
    if cfg.expression:
        from drlab.framework.faces.builtin import builtin_face

        known = builtin_face().expression_names
        badx = [e for e in cfg.expression if e not in known]
        if badx:
            raise _bad("expression", cfg.expression, f"unknown {badx}; known: {', '.join(known)}")
    if not cfg.losses or not any(float(w) != 0 for w in cfg.losses.values()):
        raise ConfigError("losses: no data term with a non-zero weight (e.g. losses.soft_iou=1)")
    if cfg.joint_losses:
        from drlab.framework.lab.registry import RegistryError, get_loss

        for name, w in cfg.joint_losses.items():
            try:
                get_loss(name)
            except RegistryError as exc:
                raise ConfigError(f"joint_losses.{name}={w}: {exc}") from None
        if not any(float(w) != 0 for w in cfg.joint_losses.values()):
            raise ConfigError("joint_losses: no data term with a non-zero weight")
    if cfg.extra_labels not in ("ignore", "background"):
        raise _bad("extra_labels", cfg.extra_labels, "use ignore or background")
    if bool(cfg.target_png) != bool(cfg.target_camera):
        which = "target_camera" if cfg.target_png else "target_png"
        raise ConfigError(f"{which}=: give both target_png and target_camera (or neither)")
    if cfg.target_png and list(cfg.views) != ["front"]:
        raise _bad(
            "views",
            cfg.views,
            "with target_png the views are the cameras of target_camera (one PNG per view)",
        )
    if cfg.target_png:
        from drlab.scenes.face_segments import split_list

        unused = [k for k in ("res", "cases", "target_kinds") if getattr(cfg, k) != _default(k)]
        if unused:
            warnings.warn(
                f"with target_png, {', '.join(unused)} {'is' if len(unused) == 1 else 'are'} "
                "not used: one case, at the label PNGs' own resolution",
                stacklevel=2,
            )
        for key in ("target_png", "target_camera"):
            for p in split_list(getattr(cfg, key)):
                if not Path(p).is_file():
                    what = "label PNG" if key == "target_png" else "camera JSON"
                    raise ConfigError(f"{key}={p}: {what} not found")


def heldout_camera(cfg: Neo3dfConfig):
    """The camera no fit sees (`heldout_*` keys; aimed at the parts' depth like the side view)."""
    from drlab.scenes.face_segments import default_camera

    return default_camera(
        cfg.heldout_res,
        cfg.distance,
        cfg.fov_deg,
        target=(0.0, 0.0, cfg.side_target_z),
        elevation_deg=cfg.elevation_deg + cfg.heldout_elevation_deg,
        azimuth_deg=cfg.heldout_azimuth_deg,
        name="heldout",
    )


def _fit_settings(cfg: Neo3dfConfig):
    """`fit.FitSettings` from the config's fields of the same names; the fit's free expression
    components are `cfg.expression`, and it uses the combinatorial Laplacian (the result is
    re-solved with the cotangent one)."""
    from drlab.runs.neo3df.fit import FitSettings

    own = {"expression_components", "laplacian", "pose_scale"}
    same = {f.name: getattr(cfg, f.name) for f in fields(FitSettings) if f.name not in own}
    return FitSettings(
        **same, expression_components=tuple(cfg.expression), laplacian="combinatorial"
    )


def _effective(cfg: Neo3dfConfig) -> dict:
    """Settings after `quick` (a smoke run of well under a minute)."""
    e = dict(
        cases=cfg.cases,
        identity_steps=cfg.identity_steps,
        parts_steps=cfg.parts_steps,
        joint_steps=cfg.joint_steps,
        local_steps=cfg.local_steps,
        res=cfg.res,
        coarse_res=cfg.coarse_res,
        eval_spp=cfg.eval_spp,
    )
    if cfg.quick:
        e.update(
            cases=min(cfg.cases, 2),
            identity_steps=min(cfg.identity_steps, 3),
            parts_steps=min(cfg.parts_steps, 5),
            joint_steps=min(cfg.joint_steps, 4),
            local_steps=min(cfg.local_steps, 2),
            res=min(cfg.res, 96),
            coarse_res=0,
            eval_spp=min(cfg.eval_spp, 4),
        )
    if cfg.target_png:  # one case at the cameras' own resolution: quick caps neither
        e.update(cases=cfg.cases, res=cfg.res)
    return e


def _stages(cfg: Neo3dfConfig, eff: dict):
    from drlab.framework.lab.registry import resolve_losses
    from drlab.runs.neo3df.fit import Stage

    late = resolve_losses(cfg.joint_losses) if cfg.joint_losses else None
    pose = ("pose",) if cfg.fit_pose and cfg.target_png else ()
    joint = ("identity", "expression", "parts") + pose
    out = []
    for name, steps, fit, coarse, blur in (
        ("identity", eff["identity_steps"], ("identity",) + pose, True, cfg.blur_identity),
        ("parts", eff["parts_steps"], ("parts", "expression"), True, cfg.blur_parts),
        ("joint", eff["joint_steps"], joint, False, cfg.blur_joint),
        ("local", eff["local_steps"], ("local",), False, cfg.blur_local),
    ):
        if steps > 0:
            losses = late if name in ("joint", "local") else None
            pr = cfg.prior_joint if name == "joint" else (1.0, 1.0)
            out.append(
                Stage(
                    name,
                    steps,
                    fit,
                    coarse,
                    float(blur[0]),
                    float(blur[1]),
                    losses,
                    prior_start=float(pr[0]),
                    prior_end=float(pr[1]),
                )
            )
    return out


def part_placement_error(V_fit: torch.Tensor, V_gt: torch.Tensor, part_masks) -> tuple:
    """(y, z): RMS over the parts of the mean y (z) displacement of each part's vertices,
    V_fit - V_gt ((N, 3) each, model units; part_masks: (N,) bools, one per part): where the
    parts ended up, identity and offset together. Identity components move the inner face in
    depth too, so the split of a part's depth into identity and offset is weakly determined
    (its common mode over the parts above all), while the placement is what the views see."""
    d = torch.stack([(V_fit[m] - V_gt[m]).double().mean(0) for m in part_masks])
    return float(d[:, 1].pow(2).mean().sqrt()), float(d[:, 2].pow(2).mean().sqrt())


def _iou_dict(names, iou) -> dict:
    """Segment name -> IoU; None for a segment in no view of either mask (NaN)."""
    return {n: None if np.isnan(float(v)) else float(v) for n, v in zip(names, iou)}


def pooled_views_iou(per_view: torch.Tensor) -> torch.Tensor:
    """Per-segment IoU (L,) over views from per-view IoUs (V, L) that are NaN where a view has
    the segment in neither mask: the mean over the views that show it (NaN where none does).
    A view where the segment is in neither the target nor the render says nothing about it:
    counted as 1.0, it raised a 3-view fit's lower-lip IoU from 0.917 (the one view that
    shows the lips) to 0.973 (probe 48 of stop 44)."""
    return torch.nanmean(per_view, dim=0)


def mean_seen(iou: torch.Tensor) -> float:
    """The mean of per-segment IoUs over the segments some view shows (1.0 if none does)."""
    seen = ~torch.isnan(iou)
    return float(iou[seen].mean()) if bool(seen.any()) else 1.0


def _min_segment(results: list):
    """The lowest per-segment `iou_after` of the cases (segments in no view left out)."""
    vals = [v for r in results for v in r["iou_after"].values() if v is not None]
    return float(min(vals)) if vals else None


def _mean(vals):
    vals = [v for v in vals if v is not None]
    return float(np.mean(vals)) if vals else None


def _group_means(results: list, key: str) -> dict:
    """{group: means of the main metrics over its cases} with group = r[key]."""
    out = {}
    for g in dict.fromkeys(r[key] for r in results):
        rs = [r for r in results if r[key] == g]
        out[g] = {
            "cases": len(rs),
            "miou_before": _mean([r["miou_before"] for r in rs]),
            "miou_after": _mean([r["miou_after"] for r in rs]),
            "miou_after_model": _mean([r["miou_after_model"] for r in rs]),
            "min_segment_iou_after": _min_segment(rs),
            "iou_after": {n: _mean([r["iou_after"][n] for r in rs]) for n in rs[0]["iou_after"]},
            **{
                k: _mean([r[k] for r in rs])
                for k in (
                    "identity_error_before",
                    "identity_error_after",
                    "identity_vertex_error_before",
                    "identity_vertex_error_after",
                    "offset_error_before",
                    "offset_error_after",
                    "offset_error_z_before",
                    "offset_error_z_after",
                    "part_z_error_before",
                    "part_z_error_after",
                    "target_miou_vs_unedited",
                    "miou_before_heldout_view",
                    "miou_after_heldout_view",
                    "miou_after_model_heldout_view",
                )
            },
        }
    return out


def check_inputs(cfg: Neo3dfConfig) -> None:
    """An external target (target_png=, target_camera=) reads as label maps with cameras: checked
    before the run directory is written (`DrlabInputError` naming the file); so is the scene's
    kind (`registry.check_scene_kind`)."""
    from drlab.framework.lab.registry import check_scene_kind
    from drlab.scenes.face_segments import FaceSegments

    check_scene_kind(cfg.scene, FaceSegments, "neo3df")
    if cfg.target_png:
        from drlab.framework.faces.builtin import builtin_face
        from drlab.runs.neo3df.targets import load_external

        load_external(
            cfg.target_png,
            cfg.target_camera,
            builtin_face(),
            warn=True,
            extra_labels=cfg.extra_labels,
        )


@experiment(
    "neo3df",
    config=Neo3dfConfig,
    check=check_inputs,
    quick=_effective,
    loss_args=("pred", "target"),
)
def run_neo3df(cfg: Neo3dfConfig, run: RunContext) -> dict:
    """Recover identity, expression and the 10 NEO-3DF part offsets from segment masks."""
    old_threads = torch.get_num_threads()
    try:
        return _run(cfg, run)
    finally:
        torch.set_num_threads(old_threads)


def _run(cfg: Neo3dfConfig, run: RunContext) -> dict:
    from drlab.framework.faces.builtin import builtin_face
    from drlab.framework.geometry.arap import clear_cache
    from drlab.framework.geometry.mesh import Mesh, save_mesh
    from drlab.framework.imaging.files import write_exr
    from drlab.framework.imaging.srgb import srgb_to_linear
    from drlab.framework.lab.files import write_json
    from drlab.framework.lab.registry import get_scene, resolve_losses
    from drlab.losses.silhouette import hard_iou, mean_iou, umi_image
    from drlab.runs.neo3df import cases as C
    from drlab.runs.neo3df.fit import JointFit, View, downsample
    from drlab.runs.neo3df.part_blend import PARTS, PartBlend, offset_names
    from drlab.runs.neo3df.targets import load_external
    from drlab.scenes.face_segments import (
        border_softness_px,
        default_camera,
        extra_blur_px,
        parser_like,
        save_target,
        segments_rgb,
    )

    eff = _effective(cfg)
    n_cases, res = eff["cases"], eff["res"]
    losses = resolve_losses(cfg.losses)
    scene_cls = get_scene(cfg.scene)
    run.seed_everything()
    t_start = time.time()
    fm = builtin_face()
    names = tuple(fm.label_names)
    external = None
    if cfg.target_png:
        external = load_external(
            cfg.target_png, cfg.target_camera, fm, warn=False, extra_labels=cfg.extra_labels
        )
        n_cases = 1
        cameras = [t.camera for t in external]
        view_names = [t.camera.name or f"view{i}" for i, t in enumerate(external)]
        view_names = [n if n not in view_names[:i] else f"{n}{i}" for i, n in enumerate(view_names)]
    else:
        aim = {
            "front": (0.0, (0.0, 0.0, 0.0)),
            "side": (cfg.side_azimuth_deg, (0, 0, cfg.side_target_z)),
        }
        view_names = list(cfg.views)
        cameras = [
            default_camera(
                res,
                cfg.distance,
                cfg.fov_deg,
                target=aim[v][1],
                elevation_deg=cfg.elevation_deg,
                azimuth_deg=aim[v][0],
                name=v,
            )
            for v in cfg.views
        ]

    def coarse_camera(cam):
        if not eff["coarse_res"] or eff["coarse_res"] >= cam.width:
            return None
        h = max(8, round(cam.height * eff["coarse_res"] / cam.width))
        return cam.with_resolution(eff["coarse_res"], h)

    fit_scenes = [
        scene_cls(fm, c, spp=cfg.spp, sppp=cfg.sppp, boundary=cfg.boundary) for c in cameras
    ]
    coarse_scenes = [
        None
        if coarse_camera(c) is None
        else scene_cls(fm, coarse_camera(c), spp=cfg.spp, sppp=cfg.sppp, boundary=cfg.boundary)
        for c in cameras
    ]
    evaluators = [scene_cls(fm, c, spp=eff["eval_spp"], sppp=1) for c in cameras]
    heldout_eval = None  # a camera no fit sees (built-in cases, where a true face exists)
    if cfg.heldout_view and external is None:
        heldout_eval = scene_cls(fm, heldout_camera(cfg), spp=eff["eval_spp"], sppp=1)
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    blend = PartBlend(fm, PARTS, anchor_radius=cfg.anchor_radius, iters=cfg.arap_iters)
    if eff["local_steps"]:
        blend.local_basis(cfg.local_centres, cfg.local_width)
    part_y = C.part_extents(fm, PARTS)
    onames = offset_names(PARTS)
    settings = _fit_settings(cfg)
    stages = _stages(cfg, eff)
    front_half = fm.template[:, 2] > 0  # where the identity error is measured

    def render_eval(V, seed):
        with torch.no_grad():
            # one seed for every view: a seed that followed the view's place in the list made the
            # reported IoU depend on the order the views were given in (0.862 against 0.909)
            return [ev.render(V, seed=seed).detach() for ev in evaluators]

    def heldout_miou(V, gt_h, c: int, salt: int):
        """mIoU of face V against `gt_h`, the true face's render from the held-out camera
        (None without one)."""
        if gt_h is None:
            return None
        with torch.no_grad():
            p = heldout_eval.render(V, seed=salt + c).detach()
        return mean_seen(iou_views([p], [gt_h], [None])[0])

    def make_case(c: int) -> dict:
        gen = torch.Generator().manual_seed(int(cfg.seed) * 1_000_003 + 7919 * c + 1)
        if external is not None:
            targets = [t.masks for t in external]
            valid = [t.valid for t in external]  # None, or (H, W) 0 where a class is left out
            return dict(
                kind="external",
                gt=targets,
                targets=targets,
                valid=valid,
                beta=None,
                psi=None,
                off=None,
            )
        kind = cfg.target_kinds[c % len(cfg.target_kinds)]
        beta, _ = fm.sample_codes(1, generator=gen, scale=cfg.identity_scale)
        beta = beta[0]
        psi = C.sample_expression(fm, gen, cfg.target_expression)
        off = C.sample_offsets(
            gen,
            part_y,
            PARTS,
            cfg.offset_max_y,
            cfg.offset_max_z,
            cfg.offset_min_frac,
            cfg.reach,
        )
        with torch.no_grad():
            V = blend.deform(fm.vertices(beta, psi).double(), off.double(), laplacian="cotangent")
        case = dict(kind=kind, beta=beta, psi=psi, off=off, V=V, edit=None, unedited=None)
        if kind in ("edited", "warped"):
            case["unedited"] = render_eval(V.float(), seed=40_000 + c)
            if kind == "edited":
                V, case["edit"] = C.edit_out_of_span(fm, V, blend, gen, strength=cfg.edit_strength)
            else:
                V, case["edit"] = C.warp_out_of_family(fm, V, gen, strength=cfg.warp_strength)
            case.update(beta=None, psi=None, off=None, V=None)  # no ground truth to match
        case["V_gt"] = V.float()  # the true face: what the held-out camera scores against
        gt = render_eval(V.float(), seed=10_000 + c)
        blur_px = cfg.target_blur_px * res / 224
        if kind == "blur":
            targets = [parser_like(g, blur_px=blur_px) for g in gt]
        elif kind == "noise":
            targets = [
                parser_like(
                    g,
                    blur_px=blur_px,
                    noise=cfg.target_noise,
                    noise_scale_px=3.0 * res / 224,
                    generator=gen,
                )
                for g in gt
            ]
        else:
            targets = gt
        case.update(gt=gt, targets=targets)
        return case

    def iou_views(preds, refs, valid):
        """(per-segment IoU over the views (L,), `pooled_views_iou`: NaN for a segment in no
        view; per-view mIoU list); `valid`: per view None or (H, W), 0 where the target's
        pixel is left out."""
        nan = float("nan")
        ious = [hard_iou(p, r, valid=v, empty=nan) for p, r, v in zip(preds, refs, valid)]
        miou = [float(mean_iou(p, r, valid=v)) for p, r, v in zip(preds, refs, valid)]
        return pooled_views_iou(torch.stack(ious)), miou

    part_masks = [fm.labels == names.index(p) for p in PARTS]
    faces_np = fm.faces.numpy().astype(np.int64)

    def errors(fit_beta, fit_psi, fit_off, case, V_fit=None) -> dict:
        """Errors of what was recovered (None where there is no ground truth); the parts'
        placement only with the fitted face V_fit (N, 3) (the per-step log skips its solve)."""
        if case["beta"] is None:
            return dict(identity=None, identity_vertex=None, expression=None, off=None, part=None)
        db = fit_beta - case["beta"]
        dv = torch.einsum("nck,k->nc", fm.shapedirs, db)[front_half]
        d = (fit_off - case["off"]).double()
        return dict(
            identity=float(db.pow(2).mean().sqrt()),
            identity_vertex=float(dv.pow(2).sum(1).mean().sqrt()),
            expression=float((fit_psi - case["psi"]).pow(2).mean().sqrt())
            if cfg.expression
            else None,
            off=(
                float(d.pow(2).mean().sqrt()),
                float(d[:, 0].pow(2).mean().sqrt()),
                float(d[:, 1].pow(2).mean().sqrt()),
            ),
            part=None if V_fit is None else part_placement_error(V_fit, case["V"], part_masks),
        )

    def sfx(i):
        return "" if i == 0 else f"_{view_names[i]}"

    def log_pictures(c, tag, preds, refs, valid, with_umi=True):
        for i, (p, r, v) in enumerate(zip(preds, refs, valid)):
            run.log_image(f"case{c:02d}/render_{tag}{sfx(i)}", segments_rgb(p))
            if with_umi:  # left-out pixels are neither union nor intersection
                img, _ = umi_image(p if v is None else p * v, r, names, scale=2)
                run.log_image(f"case{c:02d}/umi_{tag}{sfx(i)}", srgb_to_linear(img / 255.0))

    state = run.restore()
    results: list = list(state["results"]) if state else []
    fit = JointFit(fm, blend, [], stages, settings, losses)  # for the step count
    spc = fit.n_steps
    if state and state.get("steps_per_case", spc) != spc:
        # each case is a fit of its own: more steps per case cannot extend the finished ones,
        # and refitting from the first unfinished step would mix two configs in one summary
        raise ConfigError(
            f"--resume: this run fits each case in {state['steps_per_case']} steps, the "
            f"overrides make it {spc} (the stages' steps): a resumed run continues the fits it "
            "started with (more cases extend it); start a new run with --out for other steps"
        )
    first_case = run.start_step // spc if state else 0

    for c in range(first_case, n_cases):
        t_case = time.time()
        case = make_case(c)
        cdir = run.out / "images" / f"case{c:02d}"
        cdir.mkdir(parents=True, exist_ok=True)
        gt, targets = case["gt"], case["targets"]
        valid = case.get("valid") or [None] * len(cameras)
        pred0 = render_eval(fm.template, seed=20_000 + c)
        target_blur = [
            extra_blur_px(border_softness_px(t), border_softness_px(p))
            if cfg.match_target_blur
            else 0.0
            for t, p in zip(targets, pred0)
        ]
        views = []
        for i, (cam, tgt) in enumerate(zip(cameras, targets)):
            cs = coarse_scenes[i]
            views.append(
                View(
                    view_names[i],
                    fit_scenes[i],
                    tgt,
                    cs,
                    None if cs is None else downsample(tgt, cs.shape),
                    target_blur=target_blur[i],
                    valid=valid[i],
                )
            )
            save_target(
                cdir / f"target_labels{sfx(i)}.png",
                cdir / f"camera{sfx(i)}.json",
                tgt,
                cam,
                names,
                valid=valid[i],
            )
        fit = JointFit(fm, blend, views, stages, settings, losses)
        pose_start = None
        if any("pose" in g.fit for g in stages):
            turns = [math.radians(t) for t in cfg.pose_starts_deg]
            pose_start = math.degrees(fit.choose_start_pose(turns, seed=c * spc + 1))
        iou_m = None  # IoU before the local stage (set when it starts)
        V_model = None  # the fitted face before the local stage
        iou0, views0 = iou_views(pred0, gt, valid)
        iou0_t, _ = iou_views(pred0, targets, valid)
        err0 = errors(
            torch.zeros(fm.n_shape),
            torch.zeros(fm.n_expr),
            torch.zeros(len(PARTS), 2),
            case,
            fm.template.double(),
        )
        log_pictures(c, "before", pred0, gt, valid)
        log_pictures(c, "gt", gt, gt, valid, with_umi=False)
        log_pictures(c, "target", targets, targets, valid, with_umi=False)

        def guard(terms, params, gstep=None):
            if terms is not None:
                run.check_finite(gstep, terms)
            if params is not None:
                run.check_finite_grads(gstep, params)

        for gstep in run.steps(c * spc, (c + 1) * spc, desc=f"case {c}"):
            s = gstep - c * spc
            rec = fit.step(s, seed=gstep + 1, guard=lambda t, p: guard(t, p, gstep))
            rec["case"] = c
            for n, v in zip(onames, fit.offsets().flatten().tolist()):
                rec[f"offsets/{n}"] = v
            if case["beta"] is not None:
                e = errors(fit.beta(), fit.psi(), fit.offsets(), case)
                rec["fit/identity_error"] = e["identity"]
                rec["fit/offset_error"] = e["off"][0]
            done = fit.last_step_of_stage(s)
            if done is not None and done + 1 < len(stages) and stages[done + 1].name == "local":
                Vm = fit.vertices("cotangent", torch.float64).float()  # the model's own fit
                V_model = Vm
                iou_m, _ = iou_views(render_eval(Vm, seed=35_000 + c), gt, valid)
                rec["eval/miou_after_model"] = mean_seen(iou_m)
            if s == spc - 1:
                Vf = fit.vertices("cotangent", torch.float64).float()
                pred1 = render_eval(Vf, seed=30_000 + c)
                iou1, views1 = iou_views(pred1, gt, valid)
                iou1_t, views1_t = iou_views(pred1, targets, valid)
                gt_h = None  # the true face from the held-out camera (rendered once)
                if heldout_eval is not None and case.get("V_gt") is not None:
                    with torch.no_grad():
                        gt_h = heldout_eval.render(case["V_gt"], seed=50_000 + c).detach()
                err1 = errors(fit.beta(), fit.psi(), fit.offsets(), case, Vf.double())
                log_pictures(c, "after", pred1, gt, valid)
                write_exr(
                    cdir / "after_segments.exr", pred1[0].permute(1, 2, 0).numpy(), list(names)
                )
                # the 3D answers, so a user can score them from any camera of their own
                save_mesh(cdir / "fitted.obj", Mesh(Vf.numpy(), faces_np, name="fitted"))
                if case.get("V_gt") is not None:
                    save_mesh(
                        cdir / "truth.obj", Mesh(case["V_gt"].numpy(), faces_np, name="truth")
                    )
                r = {
                    "case": c,
                    "kind": case["kind"],
                    "family": TARGET_KINDS.get(case["kind"], "external"),
                    "iou_before": _iou_dict(names, iou0),
                    "iou_after": _iou_dict(names, iou1),
                    "miou_before": mean_seen(iou0),
                    "miou_after": mean_seen(iou1),
                    "miou_after_model": mean_seen(iou1 if iou_m is None else iou_m),
                    "iou_after_model": _iou_dict(names, iou1 if iou_m is None else iou_m),
                    "miou_before_heldout_view": heldout_miou(fm.template, gt_h, c, 60_000),
                    "miou_after_heldout_view": heldout_miou(Vf, gt_h, c, 70_000),
                    "miou_after_model_heldout_view": heldout_miou(
                        Vf if V_model is None else V_model, gt_h, c, 80_000
                    ),
                    "miou_before_views": dict(zip(view_names, views0)),
                    "miou_after_views": dict(zip(view_names, views1)),
                    "iou_after_views": {
                        view_names[i]: _iou_dict(names, hard_iou(p, g, valid=v))
                        for i, (p, g, v) in enumerate(zip(pred1, gt, valid))
                    },
                    "miou_before_vs_target": mean_seen(iou0_t),
                    "miou_after_vs_target": mean_seen(iou1_t),
                    "iou_after_vs_target": _iou_dict(names, iou1_t),
                    "target_miou_vs_gt": mean_seen(iou_views(targets, gt, valid)[0]),
                    "target_blur_px": dict(zip(view_names, target_blur)),
                    "target_miou_vs_unedited": None
                    if case.get("unedited") is None
                    else mean_seen(iou_views(case["unedited"], gt, valid)[0]),
                    "identity_error_before": err0["identity"],
                    "identity_error_after": err1["identity"],
                    "identity_vertex_error_before": err0["identity_vertex"],
                    "identity_vertex_error_after": err1["identity_vertex"],
                    "expression_error_before": err0["expression"],
                    "expression_error_after": err1["expression"],
                    "offset_error_before": None if err0["off"] is None else err0["off"][0],
                    "offset_error_after": None if err1["off"] is None else err1["off"][0],
                    "offset_error_y_before": None if err0["off"] is None else err0["off"][1],
                    "offset_error_y_after": None if err1["off"] is None else err1["off"][1],
                    "offset_error_z_before": None if err0["off"] is None else err0["off"][2],
                    "offset_error_z_after": None if err1["off"] is None else err1["off"][2],
                    "part_y_error_before": None if err0["part"] is None else err0["part"][0],
                    "part_y_error_after": None if err1["part"] is None else err1["part"][0],
                    "part_z_error_before": None if err0["part"] is None else err0["part"][1],
                    "part_z_error_after": None if err1["part"] is None else err1["part"][1],
                    "offsets_fit": dict(zip(onames, fit.offsets().flatten().tolist())),
                    "offsets_gt": None
                    if case.get("off") is None
                    else dict(zip(onames, case["off"].flatten().tolist())),
                    "beta_fit": fit.beta().tolist(),
                    "pose_fit": fit.pose().tolist(),
                    "local_fit": fit.local().tolist(),
                    "pose_start_deg": pose_start,
                    "beta_gt": None if case["beta"] is None else case["beta"].tolist(),
                    "psi_fit": {
                        n: float(fit.psi()[fm.expression_index(n)]) for n in cfg.expression
                    },
                    "edit": case.get("edit"),
                    "start_chosen": fit.chosen_start,
                    "start_losses": fit.start_losses() if cfg.starts > 1 else None,
                    "seconds": time.time() - t_case,
                }
                write_json(cdir / "result.json", r)
                if r["miou_after_vs_target"] < FAILED_FIT_MIOU:
                    warnings.warn(
                        f"case {c}: the fit reached mIoU {r['miou_after_vs_target']:.3f} against "
                        "its target: it did not converge (a head turned by more than ~45 "
                        "degrees, a camera far from the label map's, or another face layout)",
                        stacklevel=2,
                    )
                results.append(r)
                rec.update(
                    {"eval/miou_before": r["miou_before"], "eval/miou_after": r["miou_after"]}
                )
                if r["offset_error_after"] is not None:
                    rec.update(
                        {
                            "eval/offset_error_before": r["offset_error_before"],
                            "eval/offset_error_after": r["offset_error_after"],
                            "eval/identity_error_before": r["identity_error_before"],
                            "eval/identity_error_after": r["identity_error_after"],
                        }
                    )
            run.log_scalars(gstep, rec)
        run.checkpoint((c + 1) * spc - 1, {"results": results, "steps_per_case": spc})
        fit = views = None

    clear_cache()  # the ARAP solvers (their factors) of this run

    def mean(key):
        return _mean([r[key] for r in results])

    def mean_iou_dict(key):
        return {n: _mean([r[key][n] for r in results]) for n in names}

    fam = _group_means(results, "family")
    in_span = [r for r in results if r["family"] in ("own", "degraded")]
    return {
        "cases": len(results),
        "iou_before": mean_iou_dict("iou_before"),
        "iou_after": mean_iou_dict("iou_after"),
        "miou_before": mean("miou_before"),
        "miou_after": mean("miou_after"),
        "miou_after_model": mean("miou_after_model"),
        "identity_error_before": mean("identity_error_before"),
        "identity_error_after": mean("identity_error_after"),
        "identity_vertex_error_before": mean("identity_vertex_error_before"),
        "identity_vertex_error_after": mean("identity_vertex_error_after"),
        "expression_error_before": mean("expression_error_before"),
        "expression_error_after": mean("expression_error_after"),
        "offset_error_before": mean("offset_error_before"),
        "offset_error_after": mean("offset_error_after"),
        "offset_error_y_before": mean("offset_error_y_before"),
        "offset_error_y_after": mean("offset_error_y_after"),
        "offset_error_z_before": mean("offset_error_z_before"),
        "offset_error_z_after": mean("offset_error_z_after"),
        "part_y_error_before": mean("part_y_error_before"),
        "part_y_error_after": mean("part_y_error_after"),
        "part_z_error_before": mean("part_z_error_before"),
        "part_z_error_after": mean("part_z_error_after"),
        "miou_before_vs_target": mean("miou_before_vs_target"),
        "miou_after_vs_target": mean("miou_after_vs_target"),
        "miou_after_in_span": _mean([r["miou_after"] for r in in_span]),
        "min_segment_iou_after_in_span": _min_segment(in_span) if in_span else None,
        "miou_after_out_of_span": fam.get("out_of_span", {}).get("miou_after"),
        "miou_after_out_of_family": fam.get("out_of_family", {}).get("miou_after"),
        "miou_before_heldout_view": mean("miou_before_heldout_view"),
        "miou_after_heldout_view": mean("miou_after_heldout_view"),
        "miou_after_model_heldout_view": mean("miou_after_model_heldout_view"),
        "per_kind": _group_means(results, "kind"),
        "per_family": fam,
        "target_kinds": [r["kind"] for r in results],
        "views": view_names,
        "per_case": [
            {
                k: r[k]
                for k in (
                    "case",
                    "kind",
                    "miou_before",
                    "miou_after",
                    "miou_after_model",
                    "miou_after_heldout_view",
                    "identity_error_before",
                    "identity_error_after",
                    "offset_error_before",
                    "offset_error_after",
                    "part_z_error_before",
                    "part_z_error_after",
                    "part_y_error_after",
                )
            }
            for r in results
        ],
        "steps_per_case": spc,
        "res": cameras[0].width,  # the first view's width (kept for sweeps reading it)
        "view_sizes": {n: [c.width, c.height] for n, c in zip(view_names, cameras)},
        "seconds": time.time() - t_start,
    }
