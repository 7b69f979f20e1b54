"""NEO-3DF joint alignment: identity, expression and the 10 part offsets from segment masks.

    fit = JointFit(face_model, blend, views, stages, settings)    # views: one per camera
    for s in range(fit.n_steps):
        record = fit.step(s, seed=s + 1)                          # one Adam step
    beta, psi, offsets = fit.beta(), fit.psi(), fit.offsets()

The face is ``V = PartBlend.deform(T + S beta + E psi, offsets)`` (the ARAP part blend of
`runs.neo3df.part_blend`); every view renders its segments (`scenes.face_segments`) and the data
term is the registered losses (``losses: {name: weight}``, each called ``fn(pred, target)`` on
the Gaussian-blurred (L, H, W) segments of one view, averaged over the views), plus Gaussian
priors: ``0.5 * w * |beta / identity_scale|^2`` (and the same for psi and for the offsets, whose
depth components a frontal view barely sees).

The schedule is a list of `Stage`s run one after the other, each with its own Adam (moments
reset), its parameter set, resolution and blur annealing (a wide basin first, sharp edges last):
by default identity alone on the coarse, strongly blurred target (the face's overall shape
first), then the parts (and expression) with the identity fixed, then everything together at
full resolution. Multi-start: the first stage that fits the parts can run from several starts
(the state reached so far with different part offsets, `start_patterns`); the start whose data
loss over its last 3 steps is lowest is kept, the others are dropped.

Parameters are normalised so one Adam learning rate fits all: beta / identity_scale,
psi / expression_scale, offsets / offset_scale.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import torch

from drlab.scenes.face_segments import gaussian_blur

#: what a stage may fit
GROUPS = ("identity", "expression", "parts", "local", "pose")
#: pose parameters: rotation vector (3, radians), translation (3, model units), log scale (1)
POSE_DIM = 7


@dataclass
class Stage:
    """One block of Adam steps on a subset of the parameters."""

    name: str
    steps: int
    fit: Tuple[str, ...]  # subset of GROUPS
    coarse: bool  # render at the coarse resolution (else the full one)
    blur_start: float  # loss blur sigma at the stage's start, pixels of a 224 px view
    blur_end: float  # ... reached at `blur_frac` of the stage and kept
    losses: Optional[Dict[str, tuple]] = None  # {name: (fn, weight)}; None: the fit's losses
    prior_start: float = 1.0  # factor on the Gaussian priors' weights at the stage's start
    prior_end: float = 1.0  # ... reached (geometrically) at `blur_frac` of the stage and kept


@dataclass
class FitSettings:
    """Optimiser settings of a `JointFit` (see the experiment's config for the meaning)."""

    identity_scale: float = 0.7
    expression_scale: float = 0.3
    offset_scale: float = 0.03
    lr: float = 0.1  # normalised units per step (Adam)
    lr_end: float = 0.1  # final lr of each stage as a fraction of lr (cosine decay)
    blur_frac: float = 0.7
    identity_prior: float = 1e-3
    expression_prior: float = 1e-3
    offset_prior: float = 1e-3
    expression_components: Tuple[str, ...] = ()  # which psi components are free (names)
    starts: int = 1
    start_offsets: float = 0.5  # multi-start offsets, in units of offset_scale
    laplacian: str = "combinatorial"
    local_scale: float = 0.01  # normalisation of the local-field coefficients (model units)
    local_prior: float = 1e-3
    pose_scale: Tuple[float, float, float] = (0.1, 0.05, 0.05)
    """normalisation of the pose: rotation (radians), translation (model units), log scale"""
    pose_prior: float = 1e-3  # weight of 0.5 w |pose / pose_scale|^2


@dataclass
class View:
    """One camera's target and renderers: `full` / `coarse` are scenes with
    ``render(vertices, seed) -> (L, H, W)`` (coarse may be None), targets at their sizes."""

    name: str
    full: object
    target: torch.Tensor
    coarse: object = None
    target_coarse: Optional[torch.Tensor] = None
    target_blur: float = 0.0
    """how much softer the target's borders are than a render's (Gaussian sigma, pixels of the
    full view; `scenes.face_segments.extra_blur_px`): renders get this much more blur than the
    target in the loss, so a blurred target is compared with an equally blurred render instead
    of a sharp one (whose best soft IoU against it is a shrunken shape)"""
    valid: Optional[torch.Tensor] = None
    """(H, W) 1 / 0 at the full view's size: 0 where the target's pixel is left out (an ignored
    class, `scenes.face_segments.Target.valid`); None: every pixel counts"""

    def pick(self, coarse: bool):
        """(scene, (L, h, w) target, (h, w) valid or None) at the coarse or the full size."""
        if coarse and self.coarse is not None:
            valid = self.valid
            if valid is not None:
                valid = downsample(valid[None], self.coarse.shape)[0]
            return self.coarse, self.target_coarse, valid
        return self.full, self.target, self.valid


def masked_blur(masks: torch.Tensor, sigma: float, valid: Optional[torch.Tensor]) -> torch.Tensor:
    """(L, H, W) masks Gaussian-blurred over the valid pixels only (normalised convolution:
    blur(m v) / blur(v), then times v), so a left-out region reads neither as background
    nor as a segment near its border; `valid` None: the plain blur. Outside the image counts
    as valid background, as in `gaussian_blur` (so an all-valid `valid` gives the plain blur)."""
    if valid is None:
        return gaussian_blur(masks, sigma)
    num = gaussian_blur(masks * valid, sigma)
    den = 1.0 - gaussian_blur(1.0 - valid[None], sigma)
    return torch.where(den > 1e-6, num / den.clamp_min(1e-6), torch.zeros_like(num)) * valid


def apply_pose(V: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """(N, 3) vertices under the similarity `pose` (7,): exp(pose[6]) * R V + pose[3:6], R the
    rotation of the rotation vector pose[:3] (radians, about the origin: the model's centre);
    differentiable (matrix exponential, no singularity at 0)."""
    r = pose[:3]
    z = torch.zeros((), dtype=pose.dtype)
    K = torch.stack(
        [
            torch.stack([z, -r[2], r[1]]),
            torch.stack([r[2], z, -r[0]]),
            torch.stack([-r[1], r[0], z]),
        ]
    )
    R = torch.linalg.matrix_exp(K)
    return torch.exp(pose[6]) * (V @ R.T) + pose[3:6]


def downsample(masks: torch.Tensor, hw) -> torch.Tensor:
    """(L, H, W) coverage area-averaged to (L, h, w) (identity when the size matches)."""
    if tuple(masks.shape[-2:]) == tuple(hw):
        return masks
    return torch.nn.functional.interpolate(masks[None], size=tuple(hw), mode="area")[0]


def start_patterns(n: int, n_parts: int) -> torch.Tensor:
    """(n, n_parts, 2) multi-start offset patterns (times `FitSettings.start_offsets`, in units
    of the offset scale): start 0 is zero (the state as it is); start k >= 1 moves every part's y
    by +-1 in the k-th sign pattern (all up, all down, alternating, ...), z stays 0."""
    out = torch.zeros(n, n_parts, 2)
    pats = [
        [1.0] * n_parts,
        [-1.0] * n_parts,
        [(-1.0) ** i for i in range(n_parts)],
        [-((-1.0) ** i) for i in range(n_parts)],
    ]
    for k in range(1, n):
        out[k, :, 0] = torch.tensor(pats[(k - 1) % len(pats)]) * (1 + (k - 1) // len(pats))
    return out


class JointFit:
    """Adam over (beta, psi, offsets) through the ARAP blend and the rendered segments.

    face_model: `framework.faces.model.FaceModel`; blend: `PartBlend`; views: list of `View`;
    stages: list of `Stage`; settings: `FitSettings`; losses: ``{name: (fn, weight)}`` from
    `framework.lab.registry.resolve_losses`."""

    def __init__(
        self,
        face_model,
        blend,
        views: Sequence[View],
        stages: Sequence[Stage],
        settings: FitSettings,
        losses: Dict[str, tuple],
    ):
        if not stages:
            raise ValueError("JointFit: no stages")
        self.fm, self.blend, self.views = face_model, blend, list(views)
        self.stages, self.st, self.losses = list(stages), settings, dict(losses)
        n_p = len(blend.parts)
        self.expr_mask = torch.zeros(face_model.n_expr)
        for name in settings.expression_components:
            self.expr_mask[face_model.expression_index(name)] = 1.0
        self.n_starts = max(1, int(settings.starts))
        self._patterns = start_patterns(self.n_starts, n_p)
        # the current parameters (normalised); candidates of the multi-start stage
        self.bn = torch.zeros(face_model.n_shape)
        self.pn = torch.zeros(face_model.n_expr)
        self.on = torch.zeros(n_p, 2)
        n_local = 0 if blend.basis is None else int(blend.basis.shape[1])
        if any("local" in g.fit for g in stages) and n_local == 0:
            raise ValueError("JointFit: a 'local' stage needs blend.local_basis() first")
        self.ln = torch.zeros(n_local, 2)
        self.qn = torch.zeros(POSE_DIM)
        self._cand: List[dict] = []
        self._base: Optional[dict] = None
        # the multi-start stage: the first one that fits the parts
        self.ms_stage = next((i for i, g in enumerate(self.stages) if "parts" in g.fit), -1)
        if self.n_starts == 1:
            self.ms_stage = -1
        self._bounds = []  # (first step, last step + 1, stage index, start index)
        s = 0
        for i, stg in enumerate(self.stages):
            for k in range(self.n_starts if i == self.ms_stage else 1):
                self._bounds.append((s, s + stg.steps, i, k))
                s += stg.steps
        self.n_steps = s
        self._active = None  # (stage index, start index)
        self._opt = None
        self._params: Dict[str, torch.Tensor] = {}
        self._last_loss: Dict[int, float] = {}
        self._tail: Dict[int, list] = {}
        self.chosen_start = 0

    # -------------------------------------------------------------------------- parameters
    def beta(self) -> torch.Tensor:
        return self.bn.detach() * self.st.identity_scale

    def psi(self) -> torch.Tensor:
        return self.pn.detach() * self.st.expression_scale * self.expr_mask

    def offsets(self) -> torch.Tensor:
        return self.on.detach() * self.st.offset_scale

    def local(self) -> torch.Tensor:
        """(K, 2) local-field coefficients (model units; empty without a local basis)."""
        return self.ln.detach() * self.st.local_scale

    def pose(self) -> torch.Tensor:
        """(7,) similarity pose: rotation vector (radians), translation, log scale."""
        return self.qn.detach() * self._pose_scales()

    def _pose_scales(self) -> torch.Tensor:
        r, t, s = self.st.pose_scale
        return torch.tensor([r] * 3 + [t] * 3 + [s], dtype=self.qn.dtype)

    def vertices(self, laplacian: Optional[str] = None, dtype=torch.float32) -> torch.Tensor:
        """(N, 3) face of the current parameters (no gradient); `laplacian` of the blend
        (default: the fitting one; the experiment evaluates with "cotangent")."""
        with torch.no_grad():
            return self._vertices(laplacian, dtype)

    def _vertices(self, laplacian=None, dtype=torch.float32):
        st, on, ln = self.st, self.on, self.ln
        rest = self.fm.vertices(
            self.bn * st.identity_scale, self.pn * st.expression_scale * self.expr_mask
        )
        use_local = ln.numel() > 0 and (ln.requires_grad or float(ln.abs().max()) > 0)
        if not use_local and not on.requires_grad and float(on.abs().max()) == 0.0:
            V = rest.to(dtype)  # zero offsets: the ARAP blend returns the rest shape exactly
        else:
            off = (on * st.offset_scale).to(dtype)
            local = (ln * st.local_scale).to(dtype) if use_local else None
            V = self.blend.deform(
                rest.to(dtype), off, laplacian=laplacian or st.laplacian, local=local
            )
        if not self.qn.requires_grad and float(self.qn.abs().max()) == 0.0:
            return V
        return apply_pose(V, (self.qn * self._pose_scales()).to(dtype))

    # ---------------------------------------------------------------------------- stages
    def stage_of(self, s: int) -> Tuple[int, int, int, int]:
        """(stage index, start index, first step of the block, block length) of step s."""
        for a, b, i, k in self._bounds:
            if a <= s < b:
                return i, k, a, b - a
        raise IndexError(f"step {s} outside 0..{self.n_steps - 1}")

    def _state(self, k: int) -> dict:
        return dict(
            bn=self.bn.detach(),
            pn=self.pn.detach(),
            on=self.on.detach(),
            ln=self.ln.detach(),
            qn=self.qn.detach(),
            k=k,
        )

    def _begin(self, i: int, k: int) -> None:
        stg = self.stages[i]
        if i == self.ms_stage:
            if k == 0:
                self._base = self._state(-1)
            else:  # the previous start is done: keep it as a candidate, go back to the base
                self._cand.append(self._state(k - 1))
                self.bn, self.pn, self.ln = self._base["bn"], self._base["pn"], self._base["ln"]
                self.qn = self._base["qn"]
            self.on = self._base["on"] + self._patterns[k] * self.st.start_offsets
        groups, self._params = [], {}
        for g, name in (
            ("identity", "bn"),
            ("expression", "pn"),
            ("parts", "on"),
            ("local", "ln"),
            ("pose", "qn"),
        ):
            t = getattr(self, name).detach().clone()
            if g in stg.fit and not (g == "expression" and float(self.expr_mask.sum()) == 0):
                t.requires_grad_(True)
                groups.append({"params": [t], "lr": self.st.lr, "name": g})
            setattr(self, name, t)
            self._params[g] = t
        self._opt = torch.optim.Adam(groups) if groups else None
        self._active = (i, k)

    def _pick_start(self) -> None:
        """Keep the start with the lowest score (`start_losses`), drop the others."""
        self._cand.append(self._state(self.n_starts - 1))
        best = min(self._cand, key=lambda c: self._last_loss.get(c["k"], math.inf))
        self.bn, self.pn, self.on, self.ln = best["bn"], best["pn"], best["on"], best["ln"]
        self.qn = best["qn"]
        self.chosen_start = best["k"]
        self._cand, self._base = [], None
        self._active = None  # the next step starts a new stage (fresh Adam)

    def choose_start_pose(self, yaws: Sequence[float], seed: int) -> float:
        """Start the pose at the turn about the model's vertical axis (y), among `yaws`
        (radians), whose render of the current face best matches the targets: the first
        stage's data loss, resolution and blur, one render per candidate and view. Fitted from
        no turn, a head turned 30 degrees ended turned the other way (mIoU 0.30). Ties keep
        the first candidate. Returns the turn chosen."""
        stg = self.stages[0]
        scale = float(self._pose_scales()[1])
        best = None
        with torch.no_grad():
            for yaw in yaws:
                q = torch.zeros(POSE_DIM)
                q[1] = float(yaw) / scale
                self.qn = q
                V = self._vertices()
                data = float(self.data_loss(V, stg.coarse, stg.blur_start, seed, stg.losses)[0])
                if best is None or data < best[0]:
                    best = (data, float(yaw), q)
        self.qn = best[2]
        return best[1]

    def start_losses(self) -> Dict[int, float]:
        """{start index: its last loss in the multi-start stage}."""
        return dict(self._last_loss)

    # ------------------------------------------------------------------------------ step
    def blur_at(self, s: int) -> float:
        """Loss blur sigma (pixels of a 224 px view) at step s."""
        stg, t = self._anneal(s)
        return stg.blur_start + (stg.blur_end - stg.blur_start) * t

    def _anneal(self, s: int) -> Tuple[Stage, float]:
        """(the stage of step s, its annealing progress in [0, 1]: 1 from `blur_frac` of the
        stage on)."""
        i, _, a, n = self.stage_of(s)
        return self.stages[i], min(1.0, (s - a) / max(1.0, self.st.blur_frac * n))

    def prior_scale_at(self, s: int) -> float:
        """Factor on the prior weights at step s: the stage's prior_start -> prior_end,
        geometric over the same fraction of the stage as the blur (a continuation: the priors
        guide the early steps into the right basin, then let go, as the data term sharpens,
        of the shrinkage they cost at the optimum)."""
        stg, t = self._anneal(s)
        if stg.prior_start <= 0 or stg.prior_end <= 0:
            return stg.prior_start + (stg.prior_end - stg.prior_start) * t
        return stg.prior_start * (stg.prior_end / stg.prior_start) ** t

    def lr_at(self, s: int) -> float:
        _, _, a, n = self.stage_of(s)
        f = (s - a) / max(1, n - 1)
        return self.st.lr * (
            self.st.lr_end + (1 - self.st.lr_end) * 0.5 * (1 + math.cos(math.pi * f))
        )

    def data_loss(self, V: torch.Tensor, coarse: bool, sigma224: float, seed: int, losses=None):
        """(total data loss, {name: mean over views}, [rendered (L,H,W) per view]); `losses`
        {name: (fn, weight)} (default: the fit's)."""
        losses = self.losses if losses is None else losses
        terms: Dict[str, torch.Tensor] = {}
        preds = []
        for v in self.views:
            scene, tgt, valid = v.pick(coarse)
            pred = scene.render(V, seed=seed)
            preds.append(pred)
            sig = sigma224 * pred.shape[-1] / 224.0
            sig_t = v.target_blur * pred.shape[-1] / v.target.shape[-1]
            pb = gaussian_blur(pred, math.sqrt(sig**2 + sig_t**2))
            tb = masked_blur(tgt, sig, valid)
            if valid is not None:  # left-out pixels: neither a hit nor a miss for any term
                pb = pb * valid
            for name, (fn, w) in losses.items():
                terms[name] = terms.get(name, 0.0) + fn(pb, tb) / len(self.views)
        total = sum(w * terms[n] for n, (_, w) in losses.items())
        return total, terms, preds

    def prior_terms(self, scale: float = 1.0) -> Dict[str, torch.Tensor]:
        """{name: 0.5 * scale * w * |normalised parameters|^2} of the Gaussian priors."""
        st = self.st
        out = {}
        if st.identity_prior:
            out["identity_prior"] = 0.5 * scale * st.identity_prior * (self.bn**2).sum()
        if st.expression_prior and float(self.expr_mask.sum()) > 0:
            out["expression_prior"] = (
                0.5 * scale * st.expression_prior * ((self.pn * self.expr_mask) ** 2).sum()
            )
        if st.offset_prior:
            out["offset_prior"] = 0.5 * scale * st.offset_prior * (self.on**2).sum()
        if st.local_prior and self.ln.numel() > 0:
            out["local_prior"] = 0.5 * scale * st.local_prior * (self.ln**2).sum()
        if st.pose_prior and self.qn.requires_grad:
            out["pose_prior"] = 0.5 * scale * st.pose_prior * (self.qn**2).sum()
        return out

    def last_step_of_stage(self, s: int) -> Optional[int]:
        """The stage index if step s is the last step of that stage (of its last start)."""
        i, k, a, n = self.stage_of(s)
        last_k = self.n_starts - 1 if i == self.ms_stage else 0
        return i if (s == a + n - 1 and k == last_k) else None

    def step(self, s: int, seed: int, guard: Optional[Callable] = None) -> dict:
        """One Adam step (step s of `n_steps`); returns the step's scalars. `guard(loss_terms,
        params)` may raise on non-finite values (RunContext.check_finite and friends)."""
        i, k, a, n = self.stage_of(s)
        if self._active != (i, k):
            self._begin(i, k)
        stg = self.stages[i]
        lr = self.lr_at(s)
        if self._opt is not None:
            for g in self._opt.param_groups:
                g["lr"] = lr
        sigma = self.blur_at(s)
        V = self._vertices()
        data, terms, preds = self.data_loss(V, stg.coarse, sigma, seed, stg.losses)
        prior_scale = self.prior_scale_at(s)
        priors = self.prior_terms(prior_scale)
        loss = data + sum(priors.values())
        if guard is not None:
            guard({"total": loss, **terms, **priors}, None)
        if self._opt is not None:
            self._opt.zero_grad()
            loss.backward()
            if guard is not None:
                guard(None, self._params)
            self._opt.step()
        if i == self.ms_stage and s >= a + n - 3:  # a start's score: mean data loss, last 3 steps
            self._tail.setdefault(k, []).append(float(data.detach()))
            self._last_loss[k] = sum(self._tail[k]) / len(self._tail[k])
            if k == self.n_starts - 1 and s == a + n - 1:
                self._pick_start()
        rec = {
            "loss/total": float(loss.detach()),
            **{f"loss/{n_}": float(v.detach()) for n_, v in terms.items()},
            **{f"loss/{n_}": float(v.detach()) for n_, v in priors.items()},
            "fit/stage": i,
            "fit/start": k,
            "fit/blur_px": sigma,
            "fit/prior_scale": prior_scale,
            "fit/res": preds[0].shape[-1],
            "fit/lr": lr,
        }
        return rec
