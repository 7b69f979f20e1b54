"""runs.neo3df.fit (JointFit) and runs.neo3df.cases without the renderer: a splatting stand-in
scene (differentiable, pure torch) so the fit's mechanics and its recovery of known parameters
are checked in seconds; the real renderer is exercised by test_neo3df_run.py."""

import math

import pytest
import torch

from drlab.framework.faces.builtin import builtin_face
from drlab.losses.silhouette import fuzzy_iou_loss, soft_iou_loss
from drlab.runs.neo3df import cases as C
from drlab.runs.neo3df.fit import (
    FitSettings,
    JointFit,
    Stage,
    View,
    masked_blur,
    start_patterns,
)
from drlab.runs.neo3df.part_blend import PARTS, PartBlend
from drlab.scenes.face_segments import gaussian_blur

RES = 32


class SplatScene:
    """(L, RES, RES) soft segments: up to 120 front vertices of each label (a fixed subset)
    splat Gaussians (orthographic view of x, y in [-0.6, 0.6]); differentiable in the vertices."""

    def __init__(self, fm, sigma_px=1.5):
        t = (torch.arange(RES, dtype=torch.float32) + 0.5) / RES * 1.2 - 0.6
        self.gy, self.gx = torch.meshgrid(-t, t, indexing="ij")
        self.s = sigma_px * 1.2 / RES
        front = fm.template[:, 2] > 0.1
        self.idx = []
        for k in range(len(fm.label_names)):
            i = torch.nonzero((fm.labels == k) & front).flatten()
            self.idx.append(i[:: max(1, len(i) // 120)])
        self.calls = 0

    @property
    def shape(self):
        return RES, RES

    def render(self, V, seed=0):
        self.calls += 1
        out = []
        for i in self.idx:  # a loop over the 6 labels
            v = V[i]
            d2 = (self.gx[..., None] - v[:, 0]) ** 2 + (self.gy[..., None] - v[:, 1]) ** 2
            out.append(1 - torch.exp(-0.5 * torch.exp(-0.5 * d2 / self.s**2).sum(-1)))
        return torch.stack(out)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def fm():
    return builtin_face()


@pytest.fixture(scope="module")
def blend(fm):
    return PartBlend(fm)


def _losses(w=1.0):
    return {"soft_iou": (soft_iou_loss, w)}


def _target(fm, blend, scene, beta=None, off=None):
    with torch.no_grad():
        rest = fm.vertices(beta)
        V = rest if off is None else blend.deform(rest, off)
        return scene.render(V)


def test_stages_fit_only_their_parameters_and_recover_offsets(fm, blend):
    """Identity alone, then the offsets alone, then both; each stage leaves the others' values
    exactly as they were; the y offsets of a target made with known offsets are recovered."""
    scene = SplatScene(fm)
    off_gt = torch.zeros(5, 2)
    off_gt[:, 0] = torch.tensor([0.02, -0.015, 0.01, -0.012, 0.015])
    tgt = _target(fm, blend, scene, off=off_gt)
    stages = [
        Stage("identity", 4, ("identity",), False, 1.0, 0.5),
        Stage("parts", 30, ("parts",), False, 1.0, 0.5),
        Stage("joint", 4, ("identity", "parts"), False, 0.5, 0.5),
    ]
    st = FitSettings(lr=0.1, identity_prior=1e-2, offset_prior=1e-4)
    fit = JointFit(fm, blend, [View("front", scene, tgt)], stages, st, _losses())
    assert fit.n_steps == 38
    snap = {}
    for s in range(fit.n_steps):
        rec = fit.step(s, seed=s)
        snap[s] = (fit.beta().clone(), fit.offsets().clone())
        assert math.isfinite(rec["loss/total"])
    b3, o3 = snap[3]
    assert float(o3.abs().max()) == 0.0  # identity stage: offsets untouched
    assert float(b3.abs().max()) > 0.0
    b33, o33 = snap[33]
    assert torch.equal(b33, b3)  # parts stage: identity frozen
    err = (o33[:, 0] - off_gt[:, 0]).abs()
    assert float(err.max()) < 0.006, err  # every part's y within ~0.3 of its offset
    assert float(snap[37][0].sub(b33).abs().max()) > 0  # joint: identity moves again


def test_loss_weight_scales_the_data_term(fm, blend):
    """loss/total = w * data + priors: the weight of the `losses` dict is used."""
    scene = SplatScene(fm)
    tgt = _target(fm, blend, scene, off=torch.full((5, 2), 0.01))
    stages = [Stage("parts", 1, ("parts",), False, 1.0, 1.0)]
    recs = []
    for w in (1.0, 3.0):
        fit = JointFit(fm, blend, [View("f", scene, tgt)], stages, FitSettings(), _losses(w))
        recs.append(fit.step(0, seed=0))
    for w, r in zip((1.0, 3.0), recs):
        priors = sum(v for k, v in r.items() if k.endswith("_prior"))
        assert r["loss/total"] == pytest.approx(w * r["loss/soft_iou"] + priors, rel=1e-6)
    assert recs[0]["loss/soft_iou"] == pytest.approx(recs[1]["loss/soft_iou"], rel=1e-6)


def test_multi_start_keeps_the_best_start(fm, blend):
    """Three starts of the parts stage (zero, all parts up, all down); the target has every
    part moved DOWN by more than the basin of the zero start; the kept start is the one with
    the lowest score and its parameters are the ones carried on."""
    scene = SplatScene(fm)
    off_gt = torch.zeros(5, 2)
    off_gt[:, 0] = -0.03
    tgt = _target(fm, blend, scene, off=off_gt)
    st = FitSettings(lr=0.05, starts=3, start_offsets=1.0)
    stages = [
        Stage("parts", 6, ("parts",), False, 0.5, 0.5),
        Stage("j", 1, ("parts",), False, 0, 0),
    ]
    fit = JointFit(fm, blend, [View("f", scene, tgt)], stages, st, _losses())
    assert fit.n_steps == 3 * 6 + 1
    assert torch.equal(start_patterns(3, 5)[2, :, 0], -torch.ones(5))
    for s in range(18):
        fit.step(s, seed=s)
    scores = fit.start_losses()
    assert set(scores) == {0, 1, 2}
    assert fit.chosen_start == min(scores, key=scores.get) == 2
    assert float(fit.offsets()[:, 0].mean()) < -0.02  # carried on from the "down" start
    fit.step(18, seed=18)


def test_out_of_span_edit_is_asymmetric_and_local(fm, blend):
    """The edited faces leave the model's (symmetric) span: the left and right brows / eyes
    move by different amounts; anchors stay; the same generator seed gives the same face (to
    round-off: the fused ARAP local step sums by Dr.Jit's atomic scatter-add, whose order
    varies between calls)."""
    V = fm.template.double()

    def edit(seed):
        return C.edit_out_of_span(fm, V, blend, torch.Generator().manual_seed(seed))

    E, info = edit(3)
    E2, _ = edit(3)
    assert float((E - E2).abs().max()) < 1e-12
    assert info["brow_dy_left"] == pytest.approx(-info["brow_dy_right"])
    assert 0.0035 <= abs(info["brow_dy_left"]) <= 0.01
    names = fm.label_names
    d = E - V
    for part in ("eyebrows", "eyes"):
        m = fm.labels == names.index(part)
        left, right = m & (V[:, 0] > 0), m & (V[:, 0] < 0)
        dl, dr = float(d[left, 1].mean()), float(d[right, 1].mean())
        assert abs(dl - dr) > 0.003, (part, dl, dr)  # no symmetric offset reproduces this
    assert float(d[blend.anchor_idx].abs().max()) < 1e-9
    assert float(d.norm(dim=1).max()) < 0.05  # local, everyday-sized edits
    assert torch.isfinite(E).all()


def test_sampled_codes_are_deterministic_and_bounded(fm):
    part_y = C.part_extents(fm, PARTS)
    a = C.sample_offsets(torch.Generator().manual_seed(1), part_y, PARTS, 0.035, 0.03, 0.4, 0.6)
    b = C.sample_offsets(torch.Generator().manual_seed(1), part_y, PARTS, 0.035, 0.03, 0.4, 0.6)
    assert torch.equal(a, b) and a.shape == (5, 2)
    assert float(a[:, 0].abs().max()) <= 0.035 and float(a[:, 1].abs().min()) >= 0.4 * 0.03 - 1e-7
    psi = C.sample_expression(fm, torch.Generator().manual_seed(0), 0.3)
    on = [fm.expression_index(n) for n in C.EXPRESSION_PARTS]
    assert (psi[on] >= 0).all() and float(psi[on].sum()) > 0
    assert float(psi.abs().sum()) == pytest.approx(float(psi[on].sum()))
    assert float(C.sample_expression(fm, torch.Generator(), 0.0).abs().sum()) == 0.0


def test_prior_annealing_scales_the_priors_within_its_stage(fm, blend):
    """A stage with prior_start 1 -> prior_end 0.1: the prior terms of its first step are the
    unscaled ones, they fall geometrically (half-way at half of blur_frac of the stage) and
    stay at 0.1 x from blur_frac on; a stage with the defaults keeps 1."""
    scene = SplatScene(fm)
    tgt = _target(fm, blend, scene, off=torch.full((5, 2), 0.01))
    stages = [
        Stage("parts", 2, ("parts",), False, 1.0, 1.0),
        Stage("joint", 10, ("identity", "parts"), False, 1.0, 1.0, prior_start=1.0, prior_end=0.1),
    ]
    st = FitSettings(blur_frac=0.5, identity_prior=1e-2, offset_prior=1e-2)
    fit = JointFit(fm, blend, [View("f", scene, tgt)], stages, st, _losses())
    scales = [fit.prior_scale_at(s) for s in range(fit.n_steps)]
    assert scales[:3] == [1.0, 1.0, 1.0]  # stage 1 and the joint stage's first step
    assert scales[2 + 5 :] == pytest.approx([0.1] * 5)  # from blur_frac * 10 = 5 steps on
    assert scales[2 + 2] == pytest.approx(0.1 ** (2 / 5))
    assert all(a > b for a, b in zip(scales[2:7], scales[3:8]))
    for s in range(fit.n_steps):
        rec = fit.step(s, seed=s)
        # each step logs the factor it used
        assert rec["fit/prior_scale"] == scales[s]
    on = fit.on.detach()
    expected = 0.5 * 0.1 * 1e-2 * float((on**2).sum())
    assert fit.prior_terms(0.1)["offset_prior"].item() == pytest.approx(expected, rel=1e-6)
    assert fit.prior_terms(1.0)["offset_prior"].item() == pytest.approx(10 * expected, rel=1e-6)


def test_target_blur_compares_a_blurred_target_with_an_equally_blurred_render(fm, blend):
    """A target blurred by 1.5 px: with View.target_blur = 1.5 the renders get that much more
    blur, so the (unbiased) fuzzy IoU is ~0 at the true face; without it the sharp render
    leaves a loss many times larger there."""
    scene = SplatScene(fm, sigma_px=0.5)
    off = torch.full((5, 2), 0.01)
    tgt = gaussian_blur(_target(fm, blend, scene, off=off), 1.5)
    stages = [Stage("parts", 1, ("parts",), False, 0.5, 0.5)]
    fuzzy = {"fuzzy_iou": (fuzzy_iou_loss, 1.0)}
    V = blend.deform(fm.vertices(), off)
    loss = {}
    for tb in (0.0, 1.5):
        fit = JointFit(
            fm, blend, [View("f", scene, tgt, target_blur=tb)], stages, FitSettings(), fuzzy
        )
        loss[tb] = float(fit.data_loss(V, False, 0.5, seed=0)[0])
    assert loss[1.5] < 0.15 * loss[0.0], loss
    assert loss[1.5] < 0.02, loss


def test_masked_blur_reads_neither_the_left_out_pixels_nor_their_content():
    """Normalised convolution over the valid pixels: an all-valid mask gives the plain blur;
    a segment that runs into a left-out band keeps its value up to the band (a plain blur
    there reads the band as background: ~0.5 at its edge); what lies under the band does
    not matter; the band itself is 0."""
    m = torch.zeros(1, 24, 24)
    m[0, 4:20, 4:20] = 1
    assert torch.allclose(masked_blur(m, 2.0, torch.ones(24, 24)), gaussian_blur(m, 2.0), atol=1e-6)
    valid = torch.ones(24, 24)
    valid[:, 12:16] = 0
    cut = m * valid  # the target's masks are 0 where left out
    out = masked_blur(cut, 2.0, valid)
    assert float(out[0, 12, 11]) > 0.99 and float(gaussian_blur(cut, 2.0)[0, 12, 11]) < 0.75
    assert torch.allclose(out, masked_blur(m, 2.0, valid), atol=1e-6)
    assert float(out[0, :, 12:16].abs().max()) == 0.0
    assert masked_blur(m, 2.0, None) is not None and torch.equal(masked_blur(m, 0.0, None), m)


def test_views_iou_leaves_out_views_that_show_no_segment():
    """Per segment, the mean over the views whose target or render shows it: a view with the
    eyes in neither mask (the back of the head) counted as 1.0 and raised a 3-view fit's
    lower-lip IoU from 0.917 to 0.973."""
    from drlab.losses.silhouette import hard_iou
    from drlab.runs.neo3df.experiment import mean_seen, pooled_views_iou

    front_p, front_t = torch.zeros(2, 8, 8), torch.zeros(2, 8, 8)
    front_p[0, 0:4, 0:4] = 1
    front_t[0, 0:4, 2:6] = 1  # eyes: IoU 8 / 24 in the front view
    front_p[1, 4:8, :] = front_t[1, 4:8, :] = 1  # skin: 1
    back_p, back_t = torch.zeros(2, 8, 8), torch.zeros(2, 8, 8)
    back_p[1] = back_t[1] = 1  # the back view: skin only
    nan = float("nan")
    per_view = torch.stack(
        [hard_iou(front_p, front_t, empty=nan), hard_iou(back_p, back_t, empty=nan)]
    )
    pooled = pooled_views_iou(per_view)
    assert float(pooled[0]) == pytest.approx(8 / 24) and float(pooled[1]) == 1.0
    assert mean_seen(pooled) == pytest.approx((8 / 24 + 1) / 2)
    nobody = pooled_views_iou(torch.full((2, 2), nan))
    assert torch.isnan(nobody).all() and mean_seen(nobody) == 1.0


def test_warp_out_of_family_is_smooth_deterministic_and_off_the_handles():
    """`cases.warp_out_of_family`: the same generator seed gives the same face; displacements
    of the drawn size reach vertices far from every part handle (it is not a handle edit);
    the width changes by the drawn factor."""
    from drlab.runs.neo3df.part_blend import PARTS, PartBlend

    fm = builtin_face()
    V = fm.template.double()
    a, info = C.warp_out_of_family(fm, V, torch.Generator().manual_seed(3))
    b, _ = C.warp_out_of_family(fm, V, torch.Generator().manual_seed(3))
    assert torch.equal(a, b)
    c, _ = C.warp_out_of_family(fm, V, torch.Generator().manual_seed(4))
    assert not torch.allclose(a, c)
    bumps = info["bumps"]
    assert len(bumps) == 5
    assert all(0.08 <= bp["sigma"] <= 0.2 for bp in bumps)
    assert all(0.008 - 1e-12 <= math.hypot(*bp["displacement"]) <= 0.025 + 1e-12 for bp in bumps)
    assert 0.02 <= abs(info["width_scale"] - 1.0) <= 0.05
    # undo the width change: what is left is the bumps' field, at most their summed lengths
    d = a.clone()
    d[:, 0] = d[:, 0] / info["width_scale"]
    d = (d - V).norm(dim=1)
    assert float(d.max()) <= sum(math.hypot(*bp["displacement"]) for bp in bumps) + 1e-9
    blend = PartBlend(fm, PARTS)
    far = torch.ones(len(V), dtype=torch.bool)
    far[blend.moving_idx] = False
    assert float(d[far].max()) > 0.005  # it moves skin the handles do not carry


def test_each_stage_decays_its_lr_from_lr_to_lr_end_by_a_cosine(fm, blend):
    """Within every stage the step size starts at `lr`, ends at `lr * lr_end` and never rises,
    half-way it is their mean (a cosine); the next stage starts at `lr` again; each step logs
    the lr its optimiser used."""
    scene = SplatScene(fm)
    tgt = _target(fm, blend, scene, off=torch.full((5, 2), 0.01))
    stages = [
        Stage("parts", 5, ("parts",), False, 1.0, 1.0),
        Stage("j", 9, ("parts",), False, 1, 1),
    ]
    st = FitSettings(lr=0.2, lr_end=0.1)
    fit = JointFit(fm, blend, [View("f", scene, tgt)], stages, st, _losses())
    lrs = [fit.lr_at(s) for s in range(fit.n_steps)]
    for a, n in ((0, 5), (5, 9)):
        block = lrs[a : a + n]
        assert block[0] == pytest.approx(0.2) and block[-1] == pytest.approx(0.02)
        assert block[(n - 1) // 2] == pytest.approx(0.5 * (0.2 + 0.02))
        assert all(x >= y for x, y in zip(block, block[1:]))
    for s in range(3):
        assert fit.step(s, seed=s)["fit/lr"] == lrs[s]
        assert fit._opt.param_groups[0]["lr"] == lrs[s]
