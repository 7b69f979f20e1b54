"""LeGO losses (Eq. 9) with a CLIP-free embedding of the hierarchical renders (torch; the render
terms' block dot products in Dr.Jit kernels where a JIT variant is set, `response_dots.py`).

Shapes: vertices (N, 3) or (B, N, 3) in normalised units (head inside the unit sphere); faces
(F, 3) long; `renders` is the list per view of {pass: (H, W, C)} that
`drlab.scenes.hierarchical_face.HierarchicalFaceScene.render` returns (`normals`: unit world
normals, 0 on background; `mask`: coverage in [0, 1]).

The embedding E (`GeometricEmbedding`) stands in for LeGO's stacked 10-view CLIP embedding. Per
view, the 4-channel image [normals; mask] goes through a Gaussian pyramid (`levels` levels,
kornia: 5x5 Gaussian blur + 2x decimation); at each level a FIXED random 3x3 filter bank
(seeded, `channels` filters, no training, no data) is applied and rectified into both signs,
[relu(K*x); relu(-K*x)] (a concatenated ReLU: nonlinear, yet nothing of the image is lost, since
relu(a) - relu(-a) = a), flattened, and divided by its norm. So E is a set of unit vectors, one
per (view, level) "block": every block weighs the same whatever its resolution and content, and
E(a) - E(b) is a direction on the unit sphere of that block, not a linear image difference.
The blocks are stored end to end in one tensor (`BlockEmbedding`) and every loss reduces all
blocks at once; `GeometricEmbedding.many` embeds several meshes' renders in one batch, and its
embeddings keep their filter responses: the three render terms read those directly
(`render_term_dots`), and the unit CReLU blocks are written only when something reads `.flat`.

Loss terms (registered with `@register_loss`, resolved from the experiment's `losses:` dict;
each takes one `LegoTerms` of a D_T step and returns a scalar):

- `lego_vert`:   L_vert   = mean_v |D_T(z_ex) - M_T|^2              (units^2)
- `lego_geo`:    L_geo    = mean_blocks |E(D_T(z_ex)) - E(M_T)|^2     (L_CLIP; in [0, 4])
- `lego_across`: L_across = sum_blocks w_b (1 - cos(E(D_T(z_s)) - E(D_S(z_s)), E(M_T) - E(M_I)))
                 (the networks' style direction on a sampled code vs the exemplar pair's;
                 w_b proportional to |E(M_T) - E(M_I)| in block b, summing to 1)
- `lego_in`:     L_in     = mean_blocks 1 - cos(E(D_T(z_s)) - E(M_T), E(D_S(z_s)) - E(M_I))
                 (the identity direction inside the stylised domain vs inside the source one)
- `lego_style`:  L_style  = mean_faces 1 - n(D_T([z_s; z_e_ref])) . n(M_T)     (in [0, 2])
- `lego_transfer_prior`: mean |(D_T(z_s) - D_S(z_s)) - (M_T - M_I)|^2 on the L_style codes
                 (units^2; not in the seed: the positional anchor L_style's normals lack)

The public LeGO code computes L_in and L_across as MSE of linear differences of stacked CLIP
embeddings, which makes them algebraically the same number ((a-b)-(c-d) = (d-b)-(c-a) up to
sign); as cosines of differences of normalised blocks they are different functions
(tests/test_lego_losses.py). Cosines are "safe": cos(a, b) = a.b / sqrt((|a|^2+d^2)(|b|^2+d^2))
with d = `COS_DELTA`, so a zero difference (D_T = D_S at initialisation, a view the style does
not touch) gives cos 0 and a bounded gradient.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional, Sequence

import torch

from drlab.framework.geometry.normals import face_normals
from drlab.framework.lab.registry import register_loss
from drlab.losses.mesh import flipped_fraction, mean_vertex_distance, vertex_mse
from drlab.runs.lego import response_dots

__all__ = ["flipped_fraction", "mean_vertex_distance", "face_normals"]

COS_DELTA = 1e-3  # the safe cosine's d (embedding blocks are unit vectors)


class BlockEmbedding:
    """E of one mesh's renders: unit vectors ("blocks", one per (view, pyramid level)) stored
    end to end in one flat tensor, so the losses below reduce every block at once (one row sum
    per run of equal-sized blocks) instead of looping over blocks in Python.

    flat (D,): the blocks' entries; offsets: n + 1 block boundaries into flat. Iterating (or
    indexing) gives the blocks as 1-D views, in the order (resolution group, level, view)."""

    def __init__(self, flat: Optional[torch.Tensor], offsets: Sequence[int], responses=None):
        self._flat = flat
        self.offsets = tuple(int(o) for o in offsets)
        self._runs: Optional[tuple] = None
        # (`_Responses`, row): the filter responses this embedding is the unit CReLU of, when it
        # comes from `GeometricEmbedding.many` (flat is then made on first use: the render terms
        # read the responses directly, `render_term_dots`)
        self.responses = responses

    @property
    def flat(self) -> torch.Tensor:
        if self._flat is None:
            shared, row = self.responses
            self._flat = shared.rows()[row]
        return self._flat

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def __getitem__(self, i: int) -> torch.Tensor:
        return self.flat[self.offsets[i] : self.offsets[i + 1]]

    def __iter__(self):
        return (self[i] for i in range(len(self)))

    @property
    def runs(self) -> tuple:
        """((start, count, size), ...): maximal runs of consecutive blocks of one size (one per
        resolution group and level for `GeometricEmbedding`): each is a (count, size) matrix."""
        if self._runs is None:
            runs, o = [], self.offsets
            for i in range(len(self)):
                size = o[i + 1] - o[i]
                if runs and runs[-1][2] == size:
                    runs[-1][1] += 1
                else:
                    runs.append([o[i], 1, size])
            self._runs = tuple(tuple(r) for r in runs)
        return self._runs

    @staticmethod
    def of(blocks) -> "BlockEmbedding":
        """A BlockEmbedding as it is, or one made from a sequence of 1-D block tensors."""
        if isinstance(blocks, BlockEmbedding):
            return blocks
        flat = torch.cat([b.reshape(-1) for b in blocks])
        return BlockEmbedding.from_sizes(flat, [int(b.numel()) for b in blocks])

    @staticmethod
    def from_sizes(flat: torch.Tensor, sizes: Sequence[int]) -> "BlockEmbedding":
        """flat (D,) cut into consecutive blocks of the given sizes (summing to D)."""
        offsets = [0]
        for n in sizes:
            offsets.append(offsets[-1] + int(n))
        return BlockEmbedding(flat, offsets)


Embedding = BlockEmbedding  # what the losses take (a list of 1-D blocks is converted)


class GeometricEmbedding:
    """E(renders) -> `BlockEmbedding`, one unit vector per (view, pyramid level); see the module
    doc. `many` embeds several meshes' renders (same views) in one batched pass.

    levels: pyramid levels (1 = the full image only); channels: random filters per level (the
    block has 2 * channels * h * w entries); seed: of the filter bank (fixed: E is a fixed
    function); passes: render passes stacked as the input channels."""

    def __init__(
        self,
        levels: int = 3,
        channels: int = 8,
        seed: int = 0,
        passes: Sequence[str] = ("normals", "mask"),
    ):
        if levels < 1 or channels < 1:
            raise ValueError("GeometricEmbedding needs levels >= 1 and channels >= 1")
        self.levels, self.channels, self.passes = int(levels), int(channels), tuple(passes)
        self.seed = int(seed)
        self._filters: dict = {}

    def filters(self, in_ch: int) -> torch.Tensor:
        """(channels, in_ch, 3, 3) unit-norm Gaussian random filters (seeded)."""
        if in_ch not in self._filters:
            g = torch.Generator().manual_seed(self.seed)
            k = torch.randn(self.channels, in_ch, 3, 3, generator=g)
            self._filters[in_ch] = k / k.flatten(1).norm(dim=1)[:, None, None, None]
        return self._filters[in_ch]

    def __call__(self, renders: Sequence[dict]) -> BlockEmbedding:
        return self.many([renders])[0]

    def many(self, meshes: Sequence[Sequence[dict]]) -> List[BlockEmbedding]:
        """E of M meshes' renders (each a list of V view dicts, the same cameras): the views of
        one resolution of every mesh go through the pyramid and the filters as one batch.

        The entries of a block are stored pixel-major ((h, w, sign, filter), the layout the
        channels-last convolution writes, so nothing is copied to reorder them): every loss
        reads a block through dot products and norms only, which no fixed permutation of its
        entries changes."""
        M = len(meshes)
        first = meshes[0]
        groups: dict = {}
        for i, v in enumerate(first):  # views of one resolution go through as one batch
            groups.setdefault(tuple(v[self.passes[0]].shape[:2]), []).append(i)
        ys: list = []  # the filter responses (M * V_g, h, w, channels) per (group, level)
        sizes: list = []
        views: list = []  # V_g per entry of ys
        for idx in groups.values():
            # (M * V_g, C, H, W) mesh-major, stored channels-last (a view of the stacked images)
            x = _image_batch(meshes, idx, self.passes).permute(0, 3, 1, 2)
            k = self.filters(x.shape[1])
            lev = x
            for level in range(self.levels):
                if level:
                    lev = pyramid_down(lev)
                y = torch.nn.functional.conv2d(
                    lev.contiguous(memory_format=torch.channels_last), k, padding=1
                )
                ys.append(y.permute(0, 2, 3, 1))  # contiguous: the channels-last memory
                sizes += [2 * ys[-1][0].numel()] * len(idx)
                views.append(len(idx))
        # every (group, level)'s normalised concatenated ReLU, row m mesh m's embedding (blocks in
        # the order (group, level, view)), is written only if a loss reads it (`_Responses`)
        shared = _Responses(M, ys, views)
        offsets = BlockEmbedding.from_sizes(None, sizes).offsets
        return [BlockEmbedding(None, offsets, (shared, m)) for m in range(M)]


def _image_batch(meshes: Sequence[Sequence[dict]], idx: Sequence[int], passes) -> torch.Tensor:
    """(M * V, H, W, C) float32: row m * V + j holds view idx[j] of mesh m, its passes side by
    side along the channels (C their channel count), for M meshes' renders (lists of view dicts
    {pass: (H, W, C_p)}) and V = len(idx) views of one resolution.

    A renderer's views of one pass are usually consecutive blocks of one flat tensor
    (`BatchedRayCast.split`): those come as one view of it (`_consecutive_views`), so the
    passes are put side by side by one concatenation per pass over the meshes and one over the
    passes. Any other images are stacked one by one first (measured, 10 views of 128 px:
    2.5 -> 1.5 ms for three meshes without a gradient, 4.9 -> 3.5 ms forward and backward for
    two with one; the same values and gradients)."""
    per_pass = []
    for p in passes:
        blocks = [_consecutive_views([r[i][p] for i in idx]) for r in meshes]
        if any(b is None for b in blocks):
            per_pass.append(torch.stack([r[i][p].float() for r in meshes for i in idx]))
        else:
            per_pass.append(torch.cat(blocks))
    return torch.cat(per_pass, -1)


def _consecutive_views(images: Sequence[torch.Tensor]) -> Optional[torch.Tensor]:
    """`torch.stack(images)` (V, *shape) without a copy where the float32 images are
    contiguous views of one contiguous tensor lying end to end in this order; None otherwise.

    The result is a view of that base tensor (`_base`), so gradients reach it exactly as through
    the images; a stride trick on an image itself (`as_strided`) would not: measured, its
    gradient reached the wrong entries."""
    first = images[0]
    base = first._base
    if base is None or not base.is_contiguous() or base.dtype != torch.float32:
        return None
    n = first.numel()
    start = first.storage_offset()
    for k, t in enumerate(images):
        if (
            t._base is not base
            or t.dtype != torch.float32
            or t.shape != first.shape
            or not t.is_contiguous()
            or t.storage_offset() != start + k * n
        ):
            return None
    flat = base.view(-1)
    return flat.narrow(0, start - base.storage_offset(), len(images) * n).view(
        len(images), *first.shape
    )


class _Responses:
    """The filter responses ys[l] (M * V_l, h, w, C) (mesh-major) of M meshes' renders, one per
    (resolution group, level), with the views per entry; `rows()` their unit CReLU embeddings
    (M, D), made once, on first use."""

    def __init__(self, M: int, ys: list, views: list):
        self.M, self.ys, self.views = M, ys, views
        self._rows = None

    def rows(self) -> tuple:
        if self._rows is None:
            # with grad wherever the responses carry it, even when first read under no_grad:
            # the rows are cached for every later reader
            with torch.set_grad_enabled(any(y.requires_grad for y in self.ys)):
                self._rows = _UnitCReluRows.apply(self.M, *self.ys).unbind(0)
        return self._rows


# the 5x5 binomial blur of kornia's pyrdown followed by its exact 2x downsampling (bilinear at
# half size = the mean of each 2x2 block) is one stride-2 correlation with this 6x6 kernel
_PYR6 = torch.tensor([1.0, 5.0, 10.0, 10.0, 5.0, 1.0]) / 32.0


def pyramid_down(x: torch.Tensor) -> torch.Tensor:
    """One Gaussian pyramid level down, (B, C, H, W) -> (B, C, H // 2, W // 2): kornia's
    `pyrdown` (5x5 binomial blur, reflected border, bilinear resize to half size), computed for
    even H, W > 2 as one stride-2 6x6 correlation per channel (the blur at the pixels the
    resize reads only: a quarter of kornia's work; equal to it up to float rounding,
    tests/test_lego_losses.py). Other sizes go through kornia itself."""
    B, C, H, W = x.shape
    if H % 2 or W % 2 or H <= 2 or W <= 2:
        import kornia

        return kornia.geometry.transform.pyrdown(x.contiguous())
    # channels-last, the layout of the embedding's images and filter responses: oneDNN's
    # depthwise convolution is 2.4x faster on it than on planes (1.6 against 3.9 ms forward,
    # 3.0 against 3.8 backward at 20 x 4 x 128 x 128; the same values), and a channels-last
    # input is not copied to planes first
    xp = _ReflectPad2.apply(x)
    k = (_PYR6[:, None] * _PYR6[None]).to(x)[None, None].expand(C, 1, 6, 6).contiguous()
    # one depthwise convolution (groups=C): the same sums as a one-channel convolution of the
    # B * C planes, with a backward 3x faster (measured, 20 x 4 x 128 x 128)
    return torch.nn.functional.conv2d(xp, k, stride=2, groups=C)


class _ReflectPad2(torch.autograd.Function):
    """`F.pad(x, (2, 2, 2, 2), mode="reflect")` of (B, C, H, W) x (H, W >= 3), the same values,
    written channels-last whatever x's layout, and its backward. Slice copies on the
    (B, H, W, C) memory: 0.3 against 1.0-2.7 ms forward and ~0.5 against 2.5-4.7 backward for
    torch's own on 20-30 x 4 x 128 x 128 channels-last images (measured), whose reflection
    kernels walk planes."""

    @staticmethod
    def forward(ctx, x):
        B, C, H, W = x.shape
        xn = x.permute(0, 2, 3, 1)
        out = torch.empty(B, H + 4, W + 4, C, dtype=x.dtype, device=x.device)
        out[:, 2 : H + 2, 2 : W + 2] = xn
        # padded row p is row 2 - p (p < 2) or 2 H - p (p > H + 1) of the rows, columns alike;
        # the columns are copied from the row-padded result, so the corners reflect both ways
        for p, q in ((0, 2), (1, 1), (H + 2, H - 2), (H + 3, H - 3)):
            out[:, p, 2 : W + 2] = xn[:, q]
        for p, q in ((0, 4), (1, 3), (W + 2, W), (W + 3, W - 1)):
            out[:, :, p] = out[:, :, q]
        return out.permute(0, 3, 1, 2)

    @staticmethod
    def backward(ctx, g):
        gn = g.permute(0, 2, 3, 1)  # (B, H + 4, W + 4, C)
        H, W = gn.shape[1] - 4, gn.shape[2] - 4
        # the forward in reverse: the columns folded back onto the ones they copied, then rows
        gc = gn[:, :, 2 : W + 2].clone()
        for p, q in ((0, 2), (1, 1), (W + 2, W - 2), (W + 3, W - 3)):
            gc[:, :, q] += gn[:, :, p]
        gx = gc[:, 2 : H + 2].clone()
        for p, q in ((0, 2), (1, 1), (H + 2, H - 2), (H + 3, H - 3)):
            gx[:, q] += gc[:, p]
        return gx.permute(0, 3, 1, 2)


class _UnitCRelu(torch.autograd.Function):
    """y (B, ..., C) -> [relu(y); relu(-y)] / |y| (B, ..., 2, C), |y| the norm of each sample
    y[b] (= the norm of its concatenated ReLU, since relu(a)^2 + relu(-a)^2 = a^2; clamped at
    1e-8). One pass forward and three backward over y, instead of the five of writing it out
    (neg, two relus, cat, norm and divide) and their backwards over 2C entries."""

    @staticmethod
    def forward(ctx, y):
        dims = tuple(range(1, y.dim()))
        n = torch.linalg.vector_norm(y, dim=dims).clamp_min(1e-8)
        scale = n.reshape((-1,) + (1,) * (y.dim() - 1))
        sign = torch.tensor([[1.0], [-1.0]], dtype=y.dtype, device=y.device)
        ctx.save_for_backward(y, scale)
        return (y.unsqueeze(-2) * (sign / scale.unsqueeze(-1))).clamp_min_(0.0)

    @staticmethod
    def backward(ctx, g):
        y, scale = ctx.saved_tensors
        return _unit_crelu_backward(y, scale, g, tuple(range(1, y.dim())))


def _unit_crelu_backward(y: torch.Tensor, scale: torch.Tensor, g: torch.Tensor, dims: tuple):
    """The gradient in y of [relu(y); relu(-y)] / |y| for the output gradient g (y's shape
    with a sign axis (2) before the last), |y| = scale the norm over `dims` of each sample:
    relu's derivative per sign (0 at y = 0), then the unit-norm projection."""
    zero = torch.zeros((), dtype=y.dtype, device=y.device)
    gu = torch.where(y > 0, g.select(-2, 0), zero) - torch.where(y < 0, g.select(-2, 1), zero)
    u = y / scale
    dot = (u * gu).sum(dims, keepdim=True)
    return (gu - u * dot) / scale


def _unit_crelu_rows_shape(y: torch.Tensor, M: int):
    """(M, V, h, w, C) view of a (M * V, h, w, C) response and its per-sample norms
    (M, V, 1, 1, 1) (clamped at 1e-8)."""
    yv = y.view(M, -1, *y.shape[1:])
    n = torch.linalg.vector_norm(yv, dim=(2, 3, 4), keepdim=True).clamp_min(1e-8)
    return yv, n


class _UnitCReluRows(torch.autograd.Function):
    """`_UnitCRelu` of several responses y_l (M * V_l, h_l, w_l, C) (M meshes' views,
    mesh-major) written straight into one (M, D) tensor: row m is mesh m's chunks end to end,
    chunk l its V_l views' blocks (h_l, w_l, sign, C) each, the layout
    `torch.cat([_UnitCRelu(y_l).reshape(M, -1) for l], 1)` has, with the same values and
    without that copy (nor its backward's)."""

    @staticmethod
    def forward(ctx, M, *ys):
        lens = [2 * y.numel() // M for y in ys]
        out = torch.empty(M, sum(lens), dtype=ys[0].dtype, device=ys[0].device)
        off, saved = 0, []
        for y, n_l in zip(ys, lens):
            yv, scale = _unit_crelu_rows_shape(y, M)
            ov = out[:, off : off + n_l].view(*yv.shape[:-1], 2, yv.shape[-1])
            torch.mul(yv, 1.0 / scale, out=ov[..., 0, :])  # y / |y|, then its negative
            torch.neg(ov[..., 0, :], out=ov[..., 1, :])
            saved += [y, scale]
            off += n_l
        out.clamp_min_(0.0)
        ctx.M, ctx.lens = M, lens
        ctx.save_for_backward(*saved)
        return out

    @staticmethod
    def backward(ctx, g):
        saved, M = ctx.saved_tensors, ctx.M
        grads, off = [], 0
        for l, n_l in enumerate(ctx.lens):
            y, scale = saved[2 * l], saved[2 * l + 1]
            yv = y.view(M, -1, *y.shape[1:])
            gv = g[:, off : off + n_l].view(*yv.shape[:-1], 2, yv.shape[-1])
            grads.append(_unit_crelu_backward(yv, scale, gv, (2, 3, 4)).view(y.shape))
            off += n_l
        return (None, *grads)


def safe_cos(a: torch.Tensor, b: torch.Tensor, delta: float = COS_DELTA) -> torch.Tensor:
    """a.b / sqrt((|a|^2 + delta^2)(|b|^2 + delta^2)) for 1-D tensors (0 when either is 0)."""
    return (a * b).sum() / torch.sqrt((a.square().sum() + delta**2) * (b.square().sum() + delta**2))


def block_sum(x: torch.Tensor, e: BlockEmbedding) -> torch.Tensor:
    """(n,) per-block sums of x (D,), laid out like e.flat. The runs cut by one `torch.split`
    (its backward is one concatenation; a slice per run would fill a zero buffer of all D
    entries for each run's gradient)."""
    parts = torch.split(x, [n * d for _, n, d in e.runs])
    return torch.cat([p.reshape(n, d).sum(1) for p, (_, n, d) in zip(parts, e.runs)])


def block_cos(a: torch.Tensor, b: torch.Tensor, e: BlockEmbedding, delta: float = COS_DELTA):
    """(n,) `safe_cos` of every block of the flat vectors a, b (D,) (layout of e)."""
    ab, aa, bb = block_sum(a * b, e), block_sum(a * a, e), block_sum(b * b, e)
    return ab / torch.sqrt((aa + delta**2) * (bb + delta**2))


def embedding_loss(e_pred: Embedding, e_target: Embedding) -> torch.Tensor:
    """L_geo (stands in for L_CLIP): mean over blocks of |e_pred - e_target|^2 (= 2 - 2 cos for
    unit blocks), in [0, 4]."""
    p, t = BlockEmbedding.of(e_pred), BlockEmbedding.of(e_target)
    return (p.flat - t.flat).square().sum() / len(p)


def across_loss(
    e_style: Embedding,
    e_identity: Embedding,
    e_target_sampled: Embedding,
    e_source_sampled: Embedding,
    delta: float = COS_DELTA,
) -> torch.Tensor:
    """L_across: 1 - cos(E(D_T(z_s)) - E(D_S(z_s)), E(M_T) - E(M_I)) per block, in [0, 2]: the
    style direction across the two networks on a sampled code should be the one of the
    exemplar pair. Blocks are weighted by |E(M_T) - E(M_I)| (normalised to sum 1): a view the
    style does not touch (the eyes' part view for a nose edit) has no style direction, only
    render noise, and an unweighted mean lets that noise steer D_T."""
    st, i, t, s = (
        BlockEmbedding.of(e) for e in (e_style, e_identity, e_target_sampled, e_source_sampled)
    )
    ref = st.flat - i.flat
    w = block_sum(ref.square(), st).sqrt().detach()
    w = w / w.sum().clamp_min(1e-12)
    return (w * (1.0 - block_cos(t.flat - s.flat, ref, st, delta))).sum()


def in_loss(
    e_style: Embedding,
    e_identity: Embedding,
    e_target_sampled: Embedding,
    e_source_sampled: Embedding,
    delta: float = COS_DELTA,
) -> torch.Tensor:
    """L_in: mean over blocks of 1 - cos(E(D_T(z_s)) - E(M_T), E(D_S(z_s)) - E(M_I)), in [0, 2]:
    the identity direction inside the stylised domain (from the style exemplar to the sampled
    stylised face) should be the one inside the source domain (identity exemplar to D_S(z_s))."""
    st, i, t, s = (
        BlockEmbedding.of(e) for e in (e_style, e_identity, e_target_sampled, e_source_sampled)
    )
    return (1.0 - block_cos(t.flat - st.flat, s.flat - i.flat, st, delta)).mean()


# The render terms' per-block dot products from the five embeddings (T, I, S, X, Z) = (E(M_T),
# E(M_I), E(D_S(z_s)), E(D_T(z_ex)), E(D_T(z_s))): the differences each term compares ...
_DIFFS = ((3, 0), (4, 0), (2, 1), (4, 2), (0, 1))  # X-T, Z-T, S-I, Z-S, T-I
# ... and the dot products of those differences, one row of `render_term_dots` each
_PAIRS = ((0, 0), (1, 2), (1, 1), (2, 2), (3, 4), (3, 3), (4, 4))


def _run_segments(e: BlockEmbedding):
    """[(first block, slice of entries, count, size)] per run of equal-sized blocks of e."""
    out, block = [], 0
    for start, count, size in e.runs:
        out.append((block, slice(start, start + count * size), count, size))
        block += count
    return out


class _RenderTermDots(torch.autograd.Function):
    """(7, n) per-block dot products of the embedding differences `_DIFFS` (`_PAIRS`), from
    the five flat embeddings (D,) laid out as `layout`. Each difference is formed once,
    elementwise (accurate where two meshes nearly agree, which a difference of dot products is
    not), each dot product is one pass, and the backward writes each input's gradient once:
    the three render terms then cost a few passes over the embeddings instead of the dozens of
    temporaries (and their backwards) of writing each term out."""

    @staticmethod
    def forward(ctx, layout, *flats):
        segs = _run_segments(layout)
        diffs = [flats[u] - flats[v] for u, v in _DIFFS]
        rows = []
        for i, j in _PAIRS:
            rows.append(
                torch.cat(
                    [
                        torch.linalg.vecdot(
                            diffs[i][sl].view(c, d), diffs[j][sl].view(c, d), dim=-1
                        )
                        for _, sl, c, d in segs
                    ]
                )
            )
        ctx.segs = segs
        ctx.save_for_backward(*diffs)
        return torch.stack(rows)

    @staticmethod
    def backward(ctx, g):
        diffs = ctx.saved_tensors
        # d(row p)/d(diff k): the other factor (twice the factor itself on the diagonal)
        coef = response_dots.difference_coefficients(g, _PAIRS)  # (diff k, factor q) -> (n,)
        grads = []
        for m in range(5):
            if not ctx.needs_input_grad[1 + m]:
                grads.append(None)
                continue
            # input m enters diff k = (u, v) with sign +1 (u = m) or -1 (v = m)
            terms: dict = {}
            for (k, q), w in coef.items():
                u, v = _DIFFS[k]
                sgn = 1.0 if u == m else -1.0 if v == m else 0.0
                if sgn:
                    terms[q] = terms[q] + sgn * w if q in terms else sgn * w
            out = torch.zeros_like(diffs[0])
            for b0, sl, c, d in ctx.segs:
                seg = out[sl].view(c, d)
                for q, w in terms.items():
                    seg.addcmul_(diffs[q][sl].view(c, d), w[b0 : b0 + c, None])
            grads.append(out)
        return (None, *grads)


def render_term_dots(e_T, e_I, e_S, e_ex, e_s) -> Optional[torch.Tensor]:
    """(7, n) per-block dot products of the render terms (`_PAIRS` of the differences
    `_DIFFS`: |X-T|^2, (Z-T).(S-I), |Z-T|^2, |S-I|^2, (Z-S).(T-I), |Z-S|^2, |T-I|^2 with
    T, I, S, X, Z = E(M_T), E(M_I), E(D_S(z_s)), E(D_T(z_ex)), E(D_T(z_s))), differentiable in
    every embedding; None when the five are not laid out alike (then the terms are written
    out: `embedding_loss`, `in_loss`, `across_loss`)."""
    es = [BlockEmbedding.of(e) for e in (e_T, e_I, e_S, e_ex, e_s)]
    if any(e.offsets != es[0].offsets for e in es[1:]):
        return None
    fused = _response_plan(es)
    if fused is not None:
        return response_dots.ResponseDots.apply(*fused)
    return _RenderTermDots.apply(es[0], *(e.flat for e in es))


def _response_plan(es: Sequence[BlockEmbedding]):
    """(plan, *tensors) for `response_dots.ResponseDots` when every embedding carries its
    filter responses, laid out alike (the same views and block shapes per level) and the
    kernels can run on them; else None."""
    if any(e.responses is None for e in es):
        return None
    groups: list = []  # the distinct `_Responses`, in order of first use
    roles = []
    for e in es:
        shared, row = e.responses
        g = next((i for i, x in enumerate(groups) if x is shared), None)
        if g is None:
            groups.append(shared)
            g = len(groups) - 1
        roles.append((g, row))
    first = groups[0]
    for x in groups[1:]:
        if x.views != first.views or [y.shape[1:] for y in x.ys] != [y.shape[1:] for y in first.ys]:
            return None
    tensors = [y for x in groups for y in x.ys]
    if not response_dots.available(tensors):
        return None
    levels = tuple((v, y[0].numel()) for v, y in zip(first.views, first.ys))
    return (tuple(roles), levels, _DIFFS, _PAIRS), *tensors


def _dots_cos(ab: torch.Tensor, aa: torch.Tensor, bb: torch.Tensor, delta: float = COS_DELTA):
    """`block_cos` from the per-block dot products."""
    return ab / torch.sqrt((aa + delta**2) * (bb + delta**2))


def geo_from_dots(q: torch.Tensor) -> torch.Tensor:
    """`embedding_loss`(E(D_T(z_ex)), E(M_T)) from `render_term_dots`' rows."""
    return q[0].sum() / q.shape[1]


def in_from_dots(q: torch.Tensor, delta: float = COS_DELTA) -> torch.Tensor:
    """`in_loss` from `render_term_dots`' rows."""
    return (1.0 - _dots_cos(q[1], q[2], q[3], delta)).mean()


def across_from_dots(q: torch.Tensor, delta: float = COS_DELTA) -> torch.Tensor:
    """`across_loss` from `render_term_dots`' rows (blocks weighted by |E(M_T) - E(M_I)|)."""
    w = q[6].sqrt().detach()
    w = w / w.sum().clamp_min(1e-12)
    return (w * (1.0 - _dots_cos(q[4], q[5], q[6], delta))).sum()


def vertex_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """L_vert: mean over vertices of |pred - target|^2 (units^2); (..., N, 3) -> scalar."""
    return vertex_mse(pred, target)


def transfer_prior(pred: torch.Tensor, source: torch.Tensor, style: torch.Tensor) -> torch.Tensor:
    """mean |(pred - source) - style|^2 over codes and vertices (units^2): how far the style
    displacement pred - source (..., N, 3) of each code is from the exemplar's style (N, 3)."""
    return ((pred - source) - style).square().sum(-1).mean()


def style_weights(
    style: torch.Tensor, identity: torch.Tensor, faces: torch.Tensor, tau: float
) -> torch.Tensor:
    """Per-face weight in [0, 1] of the exemplar pair's style: w_f = min(1, |n_T - n_I| / tau),
    1 where the style exemplar's normal turned by more than ~tau radians against the identity
    exemplar's, 0 where the pair agrees. (F,) for vertices (N, 3); tau <= 0: all ones."""
    if tau <= 0:
        return torch.ones(faces.shape[0], dtype=style.dtype)
    d = (face_normals(style, faces) - face_normals(identity, faces)).norm(dim=-1)
    return (d / tau).clamp(max=1.0)


def masked_style_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    source: torch.Tensor,
    faces: torch.Tensor,
    weights: torch.Tensor,
) -> torch.Tensor:
    """L_style restricted to the exemplar's style: mean over faces of
    w_f (1 - n_pred . n_T) + (1 - w_f)(1 - n_pred . n_source), with n_T the style exemplar's
    normals and n_source those of D_S at the same (sampled) code. Where the pair does not
    differ the sampled face keeps its own normals instead of being pulled to the exemplar's
    identity. pred, source (..., N, 3); target (N, 3); weights (F,)."""
    n = face_normals(pred, faces)
    on = 1.0 - (n * face_normals(target, faces)).sum(-1)
    off = 1.0 - (n * face_normals(source, faces)).sum(-1)
    return (weights * on + (1.0 - weights) * off).mean()


def style_loss(pred: torch.Tensor, target: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """L_style: mean over faces of 1 - cos(n_pred, n_target) (dimensionless, in [0, 2]); a face
    turned inside out costs 2, so the loss sees orientation, not only the normal's line.

    "Ours" (seed): pred = D_T([z_s sampled; z_e of the reference]), target = M_T, which keeps
    animatability; the "direct" variant (seed C.2) passes pred = D_T([z_s; z_e sampled]).
    pred (..., N, 3) (batched over leading dims), target (N, 3)."""
    return (1.0 - (face_normals(pred, faces) * face_normals(target, faces)).sum(-1)).mean()


# ---------------------------------------------------------------------------- registered terms


@dataclass
class LegoTerms:
    """What one D_T step hands to every registered LeGO loss term.

    out_ex (N,3) = D_T(z_ex); target (N,3) = M_T; out_style (K,N,3) = D_T([z_s; z_e_ref]);
    faces (F,3); src_style (K,N,3) = D_S at the same codes and style_w (F,) the per-face style
    weights (`style_weights`; None: the unmasked seed form); identity (N,3) = M_I. Embeddings
    (lists of unit blocks) of M_T, M_I, D_S(z_s), D_T(z_ex), D_T(z_s) when this step renders,
    else None (the render terms are then 0)."""

    out_ex: torch.Tensor
    target: torch.Tensor
    out_style: torch.Tensor
    faces: torch.Tensor
    src_style: Optional[torch.Tensor] = None
    style_w: Optional[torch.Tensor] = None
    identity: Optional[torch.Tensor] = None
    e_T: Optional[Embedding] = None
    e_I: Optional[Embedding] = None
    e_S: Optional[Embedding] = None
    e_ex: Optional[Embedding] = None
    e_s: Optional[Embedding] = None
    extra: dict = field(default_factory=dict)
    # `render_dots`' memo: (the five embeddings it was computed from, its rows)
    _dots: Optional[tuple] = field(default=None, init=False, repr=False)

    @property
    def rendered(self) -> bool:
        return self.e_T is not None

    def render_dots(self) -> Optional[torch.Tensor]:
        """`render_term_dots` of this step's embeddings, computed once for the three render
        terms (None when not rendered, or when the embeddings are not laid out alike)."""
        if not self.rendered:
            return None
        es = (self.e_T, self.e_I, self.e_S, self.e_ex, self.e_s)
        if self._dots is None or any(a is not b for a, b in zip(self._dots[0], es)):
            self._dots = (es, render_term_dots(*es))
        return self._dots[1]


def _zero() -> torch.Tensor:
    return torch.zeros(())


@register_loss("lego_vert")
def lego_vert(t: LegoTerms) -> torch.Tensor:
    """L_vert: vertices of D_T(z_ex) vs M_T (mean squared distance)."""
    return vertex_loss(t.out_ex, t.target)


@register_loss("lego_geo")
def lego_geo(t: LegoTerms) -> torch.Tensor:
    """L_geo (L_CLIP): embedding of D_T(z_ex) vs that of M_T."""
    if not t.rendered:
        return _zero()
    q = t.render_dots()
    return embedding_loss(t.e_ex, t.e_T) if q is None else geo_from_dots(q)


@register_loss("lego_in")
def lego_in(t: LegoTerms) -> torch.Tensor:
    """L_in: directional, E(D_T(z_s)) - E(M_T) vs E(D_S(z_s)) - E(M_I)."""
    if not t.rendered:
        return _zero()
    q = t.render_dots()
    return in_loss(t.e_T, t.e_I, t.e_s, t.e_S) if q is None else in_from_dots(q)


@register_loss("lego_across")
def lego_across(t: LegoTerms) -> torch.Tensor:
    """L_across: directional, E(D_T(z_s)) - E(D_S(z_s)) vs E(M_T) - E(M_I)."""
    if not t.rendered:
        return _zero()
    q = t.render_dots()
    return across_loss(t.e_T, t.e_I, t.e_s, t.e_S) if q is None else across_from_dots(q)


@register_loss("lego_style")
def lego_style(t: LegoTerms) -> torch.Tensor:
    """L_style: face normals of D_T([z_s; z_e_ref]) vs those of M_T (where the exemplar pair
    differs, when `style_w` is given; elsewhere vs D_S's at the same code)."""
    if t.style_w is None or t.src_style is None:
        return style_loss(t.out_style, t.target, t.faces)
    return masked_style_loss(t.out_style, t.target, t.src_style, t.faces, t.style_w)


@register_loss("lego_transfer_prior")
def lego_transfer_prior(t: LegoTerms) -> torch.Tensor:
    """Prior on the sampled codes' style displacement: mean over codes and vertices of
    |(D_T(z_s) - D_S(z_s)) - (M_T - M_I)|^2 (units^2; not in the seed). L_style compares normals
    only, which a translation or a uniform scale of the face leaves unchanged: without a
    positional anchor the code-dependent weights drift along those directions on held-out
    codes. The prior keeps every code's displacement at the exemplar's (displacement
    transfer) unless the other terms pay for a change."""
    if t.src_style is None or t.identity is None:
        raise ValueError("lego_transfer_prior needs src_style and identity (make_terms sets them)")
    return transfer_prior(t.out_style, t.src_style, t.target - t.identity)


RENDER_TERMS = ("lego_geo", "lego_in", "lego_across")
