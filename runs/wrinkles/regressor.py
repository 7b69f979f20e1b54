"""Parameter regressor: a VGG-11 + global-average-pooling CNN (seed B.1, Table 1) scaled down.

Table 1's layer pattern with the widths divided by 64 / `width` (default 8), and batch
normalisation after every convolution (trains from scratch in a few thousand steps on a CPU):

    conv3-w, bn, relu, maxpool2 | conv3-2w, bn, relu, maxpool2 | conv3-4w, bn, relu
    | conv3-4w, bn, relu, maxpool2 | conv3-8w, bn, relu | conv3-8w, bn, relu, maxpool2
    | conv3-8w, bn, relu | conv3-16w, bn, relu, maxpool2
    | global average pooling | FC-fc, relu, dropout | FC-fc, relu, dropout | FC-11, sigmoid

Two input modes, one network each (same architecture):
* "map": a displacement map, standardised ((h - mean) / std: the depth scale is unknown);
* "shading": a rendered shading image under a known point light, divided by the flat patch's
  shading under that light (the fall-off), then by its mean (albedo and intensity unknown),
  minus 1; the light's unit direction seen from the patch centre is concatenated to the pooled
  features. Several images (one per light) are averaged in the
  output space.

Outputs are the 11 parameters in the unit cube, except the orientation: (u, v) and (-u, -v)
describe the same wrinkles, so the network predicts the doubled-angle pair
(r cos 2a, r sin 2a) (mapped to [0, 1]) instead (`to_target` / `from_target`).

Training (`train_regressor`): MSE, Adam, random 2D crops of the database maps (textures are
stationary; GAP makes the network size-agnostic, and the full map is used at inference),
random rotations by 90 degrees and mirror flips (labels transformed accordingly); shading
inputs are rendered on the fly by the analytic Lambert model (`scenes.skin_patch.
analytic_shading`, which Mitsuba's bump mode matches within 2%) under random lights and depth
scales, with 1% pixel noise. The last `val_fraction` of the database is held out: parameter
error of both modes and of the nearest-neighbour initialiser of `fitting.SyntheticDatabase`
(the database entry with the smallest texture loss) on the same held-out maps.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass
from typing import Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from drlab.framework import numerics
from drlab.runs.wrinkles.microgeometry import N_PARAMS

MODES = ("map", "shading")
# the canonical lights of the held-out nearest-neighbour comparison (the experiment's first two)
EVAL_LIGHTS = ([0.8, 0.0, 1.5], [-0.4, 0.7, 1.6])


@dataclass
class RegressorConfig:
    width: int = 8  # channels of the first conv (VGG-11's 64 / 8: 8, 16, 32, 32, 64...)
    fc: int = 256  # width of the two fully connected layers
    dropout: float = 0.1  # dropout after each fully connected layer
    crop: int = 64  # training crop in px (inference uses the whole map)
    steps: int = 4000  # Adam steps per mode
    batch: int = 32  # maps per step
    lr: float = 3e-3  # Adam learning rate (cosine decay to 5%)
    val_fraction: float = 0.1  # last fraction of the database held out for the report
    seed: int = 0  # weights, batches, augmentation


# ------------------------------------------------------------------------ label transforms
def to_target(z: np.ndarray) -> np.ndarray:
    """(..., 11) unit parameters -> (..., 11) regression targets in [0, 1] (orientation as the
    doubled angle (r cos 2a, r sin 2a), each mapped by (x + 1) / 2)."""
    z = np.asarray(z, np.float64)
    u, v = 2 * z[..., 1] - 1, 2 * z[..., 2] - 1
    t = z.copy()
    t[..., 1] = (u * u - v * v) / np.maximum(np.hypot(u, v), 1e-12)  # r cos 2a
    t[..., 2] = 2 * u * v / np.maximum(np.hypot(u, v), 1e-12)  # r sin 2a
    t[..., 1:3] = (t[..., 1:3] + 1) / 2
    return t


def from_target(t: np.ndarray) -> np.ndarray:
    """Inverse of `to_target` (the orientation sign is chosen with u >= 0)."""
    t = np.clip(np.asarray(t, np.float64), 0.0, 1.0)
    c2, s2 = 2 * t[..., 1] - 1, 2 * t[..., 2] - 1
    r = np.minimum(np.hypot(c2, s2), 1.0)
    a = 0.5 * np.arctan2(s2, c2)
    z = t.copy()
    z[..., 1] = (r * np.cos(a) + 1) / 2
    z[..., 2] = (r * np.sin(a) + 1) / 2
    return z


def _dihedral_labels(t: torch.Tensor, k: torch.Tensor, flip: torch.Tensor) -> torch.Tensor:
    """Targets of maps rotated by k x 90 degrees counter-clockwise after an optional mirror
    (columns reversed): the angle a -> pi - a (mirror), then a + k pi / 2, so the doubled-angle
    pair is conjugated, then rotated by k pi."""
    t = t.clone()
    c2, s2 = 2 * t[:, 1] - 1, 2 * t[:, 2] - 1
    s2 = torch.where(flip, -s2, s2)
    sign = torch.where(k % 2 == 1, -1.0, 1.0)
    t[:, 1], t[:, 2] = (sign * c2 + 1) / 2, (sign * s2 + 1) / 2
    return t


# ------------------------------------------------------------------------------- network
class VGGGAP(torch.nn.Module):
    """VGG-11 + GAP scaled by `width` (module docstring); `extra` inputs join the pooled
    features (the light direction of the shading mode)."""

    def __init__(self, width: int = 16, fc: int = 256, dropout: float = 0.1, extra: int = 0):
        super().__init__()
        w = int(width)
        plan = [(w, True), (2 * w, True), (4 * w, False), (4 * w, True)]
        plan += [(8 * w, False), (8 * w, True), (8 * w, False), (16 * w, True)]
        layers, c = [], 1
        for out, pool in plan:
            layers += [
                torch.nn.Conv2d(c, out, 3, padding=1, bias=False),
                torch.nn.BatchNorm2d(out),
                torch.nn.ReLU(inplace=True),
            ]
            if pool:
                layers.append(torch.nn.MaxPool2d(2))
            c = out
        self.features = torch.nn.Sequential(*layers)
        self.extra = int(extra)
        self.head = torch.nn.Sequential(
            torch.nn.Linear(c + self.extra, fc),
            torch.nn.ReLU(inplace=True),
            torch.nn.Dropout(dropout),
            torch.nn.Linear(fc, fc),
            torch.nn.ReLU(inplace=True),
            torch.nn.Dropout(dropout),
            torch.nn.Linear(fc, N_PARAMS),
        )
        self.config = {"width": w, "fc": int(fc), "dropout": float(dropout), "extra": self.extra}

    def forward(self, x: torch.Tensor, extra: Optional[torch.Tensor] = None) -> torch.Tensor:
        """x (B, 1, H, W) with H, W multiples of 32 -> (B, 11) targets in [0, 1]."""
        f = self.features(x).mean((2, 3))
        if self.extra:
            f = torch.cat([f, extra.to(f)], 1)
        return torch.sigmoid(self.head(f))


# -------------------------------------------------------------------------------- inputs
def standardise_map(h: torch.Tensor) -> torch.Tensor:
    """(B, H, W) heights -> (B, 1, H, W), zero mean, unit std per map."""
    h = torch.as_tensor(h, dtype=torch.float32)
    if h.ndim == 2:
        h = h[None]
    m = h.mean((1, 2), keepdim=True)
    s = h.std((1, 2), keepdim=True).clamp_min(1e-8)
    return ((h - m) / s)[:, None]


def flat_shading(light_pos, size: int, side: float = 0.6) -> torch.Tensor:
    """(..., size, size) shading of the flat patch under the light(s): the fall-off and
    obliquity that `normalise_shading` divides out."""
    z = torch.zeros((size, size))
    from drlab.scenes.skin_patch import analytic_shading

    return analytic_shading(z, light_pos, side, 1.0)


def normalise_shading(img: torch.Tensor, light_pos=None, side: float = 0.6) -> torch.Tensor:
    """(B, H, W) or (H, W, 3) shading -> (B, 1, H, W) grey relief contrast: the image divided
    by the flat patch's shading under `light_pos` (illumination fall-off removed; none when
    None), then by its mean, minus 1 (albedo and intensity drop out)."""
    x = torch.as_tensor(img, dtype=torch.float32)
    if x.ndim == 3 and x.shape[-1] in (1, 3):
        x = x.mean(-1)[None]
    elif x.ndim == 2:
        x = x[None]
    if light_pos is not None:
        f = flat_shading(
            torch.as_tensor(np.asarray(light_pos, np.float64), dtype=torch.float32),
            x.shape[-1],
            side,
        )
        x = x / f.reshape(-1, *x.shape[-2:]).clamp_min(1e-12)
    return (x / x.mean((1, 2), keepdim=True).clamp_min(1e-8) - 1.0)[:, None]


def light_direction(light_pos) -> torch.Tensor:
    """(..., 3) unit direction from the patch centre towards the light."""
    p = torch.as_tensor(np.asarray(light_pos, np.float64), dtype=torch.float32)
    return p / p.norm(dim=-1, keepdim=True)


def transform_light(l: np.ndarray, k: int, flip: bool) -> np.ndarray:
    """Light position (3,) in the frame of a map mirrored (x -> -x) if `flip`, then rotated by
    k x 90 degrees counter-clockwise (+y up): the light that shades the transformed map alike."""
    x, y, z = (float(v) for v in l)
    if flip:
        x = -x
    for _ in range(k % 4):
        x, y = -y, x
    return np.array([x, y, z])


def canonical_transform(light) -> tuple[int, bool]:
    """(k, flip) that brings the light's azimuth into [0, 45] degrees (the shading network sees
    only such lights: the image is transformed instead, the labels back with
    `_dihedral_labels`, which is its own inverse on the doubled-angle pair)."""
    for flip in (False, True):
        for k in range(4):
            x, y, _ = transform_light(np.asarray(light, np.float64), k, flip)
            a = math.atan2(y, x)
            if -1e-9 <= a <= math.pi / 4 + 1e-9:
                return k, flip
    return 0, False


def dihedral_image(x: torch.Tensor, k: int, flip: bool) -> torch.Tensor:
    """(..., H, W) image mirrored (columns reversed) if `flip`, then rot90 k times (CCW)."""
    if flip:
        x = torch.flip(x, [-1])
    return torch.rot90(x, k, (-2, -1))


def random_lights(g: torch.Generator, n: int, canonical: bool = True) -> torch.Tensor:
    """(n, 3) light positions: azimuth uniform in [0, 45] degrees (`canonical`) or all round,
    elevation 35-80 degrees, distance 1.2-2.5."""
    if canonical:
        az = torch.rand(n, generator=g) * (math.pi / 4)
    else:
        az = (torch.rand(n, generator=g) * 2 - 1) * math.pi
    el = torch.deg2rad(35 + 45 * torch.rand(n, generator=g))
    dist = 1.2 + 1.3 * torch.rand(n, generator=g)
    return torch.stack(
        [
            dist * torch.cos(el) * torch.cos(az),
            dist * torch.cos(el) * torch.sin(az),
            dist * torch.sin(el),
        ],
        1,
    )


def _batch(maps, targets, idx, cfg, g, mode, side, height_scale):
    from drlab.scenes.skin_patch import analytic_shading

    h = torch.as_tensor(maps[idx.numpy()].astype(np.float32))
    t = torch.as_tensor(targets[idx.numpy()], dtype=torch.float32)
    b = len(idx)
    k = torch.randint(0, 4, (b,), generator=g)
    flip = torch.rand(b, generator=g) < 0.5
    h = torch.where(flip[:, None, None], torch.flip(h, [2]), h)
    h = torch.stack([torch.rot90(hh, int(kk), (0, 1)) for hh, kk in zip(h, k)])
    t = _dihedral_labels(t, k, flip)
    extra = None
    if mode == "shading":
        lights = random_lights(g, b)
        scale = height_scale * torch.exp((torch.rand(b, generator=g) * 2 - 1) * math.log(2.0))
        img = analytic_shading(
            h * (scale / height_scale)[:, None, None], lights, side, height_scale
        )
        img = img * (1 + 0.01 * torch.randn(img.shape, generator=g))
        x = normalise_shading(img, lights, side)
        extra = light_direction(lights)
    else:
        x = standardise_map(h)
    n = h.shape[-1]
    c = cfg.crop
    if c < n:
        r0 = torch.randint(0, n - c + 1, (b,), generator=g)
        c0 = torch.randint(0, n - c + 1, (b,), generator=g)
        x = torch.stack([xx[:, r : r + c, q : q + c] for xx, r, q in zip(x, r0, c0)])
    return x, t, extra


class Regressor:
    """The two trained networks and their held-out residuals; `predict_*` return unit
    parameters (11,) (numpy)."""

    def __init__(self, nets: dict, info: dict):
        self.nets, self.info = nets, info
        for n in nets.values():
            n.eval()

    @property
    def sigma(self) -> np.ndarray:
        """(11,) held-out RMS error of the shading mode per target coordinate."""
        return np.asarray(self.info["val_rms_target"]["shading"], np.float64)

    def predict_targets_map(self, height) -> np.ndarray:
        with torch.no_grad():
            return self.nets["map"](_crop32(standardise_map(height))).numpy().mean(0)

    def predict_map(self, height) -> np.ndarray:
        """Unit parameters from a displacement map (H, W) (any depth scale)."""
        return from_target(self.predict_targets_map(height))

    def predict_targets_shading(
        self, images: Sequence, lights: Sequence, side: float = 0.6
    ) -> np.ndarray:
        """Mean over the images of the shading network's targets; each (image, light) pair is
        brought into the canonical frame (`canonical_transform`) and its labels back."""
        outs = []
        for img, l in zip(images, np.asarray(lights, np.float64).reshape(-1, 3)):
            k, flip = canonical_transform(l)
            x = dihedral_image(normalise_shading(img, l, side), k, flip)
            ex = light_direction(transform_light(l, k, flip)[None])
            with torch.no_grad():
                t = self.nets["shading"](_crop32(x), ex)
            outs.append(_dihedral_labels(t, torch.tensor([k]), torch.tensor([flip]))[0].numpy())
        return np.mean(outs, 0)

    def predict_shading(self, images: Sequence, lights: Sequence, side: float = 0.6) -> np.ndarray:
        """Unit parameters from shading images (one per light position, patch frame)."""
        return from_target(self.predict_targets_shading(images, lights, side))


def _crop32(x: torch.Tensor) -> torch.Tensor:
    """Centre crop to a multiple of 32 px (the network pools 5 times)."""
    n = x.shape[-1] // 32 * 32
    o = (x.shape[-1] - n) // 2
    return x[..., o : o + n, o : o + n]


def train_network(
    db, mode: str, cfg: RegressorConfig, n_train: int, side=0.6, height_scale=0.004, progress=None
) -> tuple[VGGGAP, list]:
    """Train one mode's network on the first `n_train` database entries; returns (net, losses)."""
    torch.manual_seed(cfg.seed + (0 if mode == "map" else 1))
    net = VGGGAP(cfg.width, cfg.fc, cfg.dropout, extra=3 if mode == "shading" else 0)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(s, cfg.steps) / cfg.steps))
    )
    g = torch.Generator().manual_seed(cfg.seed * 7 + (11 if mode == "map" else 13))
    targets = to_target(db.z)
    losses = []
    net.train()
    it = range(cfg.steps)
    if progress is not None:
        it = progress(it)
    for _ in it:
        idx = torch.randint(0, n_train, (cfg.batch,), generator=g)
        x, t, extra = _batch(db.maps, targets, idx, cfg, g, mode, side, height_scale)
        loss = F.mse_loss(net(x, extra), t)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
    net.eval()
    return net, losses


def evaluate(
    reg: "Regressor",
    db,
    val: np.ndarray,
    n_train: int,
    side=0.6,
    height_scale=0.004,
    nn_entries: int = 1000,
) -> dict:
    """Held-out parameter error (`fitting.param_error`, mean over `val`) of both modes and of
    the nearest-neighbour initialiser (texture loss over the first `nn_entries` training maps,
    analytic shading under EVAL_LIGHTS)."""
    from drlab.runs.wrinkles.fitting import param_error
    from drlab.runs.wrinkles.nearest import NearestNeighbour
    from drlab.scenes.skin_patch import analytic_shading

    lights = np.asarray(EVAL_LIGHTS)
    nn = NearestNeighbour.from_maps(
        db.maps[: min(n_train, nn_entries)],
        db.z[: min(n_train, nn_entries)],
        lights,
        side,
        height_scale,
    )
    errs = {"regressor_map": [], "regressor_shading": [], "nearest_neighbour": []}
    resid = {"map": [], "shading": []}
    for i in val:
        h = torch.as_tensor(db.maps[i].astype(np.float32))
        zt = db.z[i]
        imgs = [analytic_shading(h, l, side, height_scale) for l in lights]
        tm = reg.predict_targets_map(h)
        ts = reg.predict_targets_shading(imgs, lights, side)
        resid["map"].append(tm - to_target(zt))
        resid["shading"].append(ts - to_target(zt))
        errs["regressor_map"].append(param_error(from_target(tm), zt))
        errs["regressor_shading"].append(param_error(from_target(ts), zt))
        errs["nearest_neighbour"].append(param_error(nn.query(imgs)[0], zt))
    out = {f"val_param_error_{k}": float(np.mean(v)) for k, v in errs.items()}
    out["val_rms_target"] = {
        m: np.sqrt(np.mean(np.square(r), 0)).tolist() for m, r in resid.items()
    }
    out["val_maps"] = int(len(val))
    out["nn_entries"] = int(min(n_train, nn_entries))
    out["param_error_of_box_centre"] = float(
        np.mean([param_error(np.full(N_PARAMS, 0.5), db.z[i]) for i in val])
    )
    return out


def config_hash(cfg: RegressorConfig, db_hash: str) -> str:
    # trained on one torch thread (build.py); the CPU code path is part of the result
    from drlab.losses.texture import BANK_VERSION

    d = {"regressor": asdict(cfg), "database": db_hash, "version": 1}
    d["texture_bank"] = BANK_VERSION  # its info's nearest-neighbour error is by texture loss
    blob = json.dumps({**d, "numerics": numerics.signature(threads=False)}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def build_regressor(
    db, db_hash: str, cfg: RegressorConfig, cache=None, log=print, progress=None
) -> Regressor:
    """Both networks for (database, cfg), from the cache when present (see module docstring)."""
    from tqdm import tqdm

    from drlab.runs.wrinkles.database import cache_dir, load_blob, save_blob

    d = cache_dir() if cache is None else cache
    path = d / f"regressor-{config_hash(cfg, db_hash)}.pt"
    blob = load_blob(path)
    if blob is not None:
        nets = {}
        for m in MODES:
            net = VGGGAP(**blob["arch"][m])
            net.load_state_dict(blob["state"][m])
            nets[m] = net
        return Regressor(nets, dict(blob["info"], cached=True, path=str(path)))
    t0 = time.time()
    n = len(db)
    n_val = max(1, int(round(cfg.val_fraction * n)))
    n_train = n - n_val
    nets, curves = {}, {}
    for m in MODES:
        log(f"regressor: training the {m} network ({cfg.steps} steps on {n_train} maps)")
        off = None if progress is None else not progress  # None: a bar only on a terminal
        bar = lambda it, m=m, off=off: tqdm(it, desc=f"regressor {m}", leave=False, disable=off)  # noqa: E731
        nets[m], curves[m] = train_network(db, m, cfg, n_train, progress=bar)
    t1 = time.time()
    reg = Regressor(nets, {})
    reg.info = evaluate(reg, db, np.arange(n_train, n), n_train)
    info = {
        **reg.info,
        "seconds": time.time() - t0,
        "train_seconds": t1 - t0,
        "final_train_mse": {m: float(np.mean(c[-50:])) for m, c in curves.items()},
        "config": asdict(cfg),
    }
    save_blob(
        path,
        {
            "arch": {m: nets[m].config for m in MODES},
            "state": {m: nets[m].state_dict() for m in MODES},
            "info": info,
        },
    )
    reg.info = dict(info, cached=False, path=str(path))
    return reg
