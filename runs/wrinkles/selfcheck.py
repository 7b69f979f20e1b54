"""Checks of a capture's fit (`drlab fit wrinkles`) that need no relief model.

The fit explains the captures with the simulator's relief and one Lambertian albedo, set so that
the mean re-render matches the mean capture. Where the simulator's relief cannot show the
capture's (too shallow, too deep, another pattern, none at all), the fit still ends with
numbers, and the albedo takes up the difference in mean shading: a Lambertian relief with a
mean slope of 32 degrees darkens the mean shading, and a fit that gives it 16 degrees put the
albedo 25 % low (probe 50). Photometric stereo (`photometric_stereo`, >= 3 lights) measures each
pixel's normal and albedo from the same images without any relief model, so it checks:

* the albedo: the mean of the per-pixel albedos against the fit's (`ALBEDO_TOLERANCE`);
* the relief: the mean angle of the normals to the patch's mean normal, against the fitted
  relief's (`SLOPE_RATIO`): a flat capture shows ~0 degrees, where the simulator's smallest
  relief has ~0.5;
* the patch's tilt: the angle of the mean normal to +z (`TILT_WARN_DEG`); the fit assumes the
  patch lies in the plane z = 0 of the lights' frame.

Every number goes into summary.json (``photometric_stereo``); a check that fails warns.
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

#: the fit's albedo may differ from photometric stereo's by this fraction (mean of the channels)
#: before it warns: 1-3 % on captures the simulator reproduces, 15-25 % where its relief was 2-3x
#: too shallow (probe 50's deep grooves)
ALBEDO_TOLERANCE = 0.10
#: the fitted relief's mean slope may be this many times photometric stereo's (or 1 / this)
#: before it warns: 0.4-1.5x on other generators' reliefs, 300000x on a flat patch
SLOPE_RATIO = 3.0
#: a fit whose texture loss ends above this warns: 0.018-0.16 on captures of the simulator's
#: relief and of other generators' (probes 50, 59, an independent shader), 0.42-1.05 on captures
#: of parallel or crossing Gaussian grooves, which the fit reproduced with 40 % of their relief
#: and slope ratios of 0.42-0.49 (inside `SLOPE_RATIO`, as other generators' reliefs are too)
TEXTURE_LOSS_WARN = 0.3
#: a mean normal further than this from +z warns (the fit's patch lies in z = 0)
TILT_WARN_DEG = 5.0
#: a capture whose albedo map (`photometric_check`) spreads by more than this (robust
#: half-range over the mean) is divided by it before the fit, which has one albedo: 0.001-0.016
#: on uniform captures (cast shadows included), 0.05 for a plane tilted by 8.5 degrees (whose
#: points photometric stereo takes on z = 0), 0.21 for a +-30 % albedo, which the fit read as a
#: relief 4x too deep (probe 50)
ALBEDO_SPREAD = 0.08
#: photometric stereo runs on images of at most this many pixels a side (area resampled)
MAX_SIZE = 512
#: the relief of a fit whose depth multiplier is within this fraction of its search range's
#: end is said to be at the bound
BOUND_TOLERANCE = 1e-3


def mean_slope_deg(normals: np.ndarray, valid: Optional[np.ndarray] = None) -> tuple:
    """(mean angle of the normals to their mean direction, angle of that direction to +z), both
    in degrees, over the `valid` pixels ((H, W) bool; all when None) of unit `normals`
    (H, W, 3). The first is the relief's slope with any tilt of the whole patch removed."""
    n = np.asarray(normals, np.float64).reshape(-1, 3)
    if valid is not None:
        n = n[np.asarray(valid).reshape(-1)]
    if len(n) == 0:
        return float("nan"), float("nan")
    m = n.mean(0)
    m = m / max(float(np.linalg.norm(m)), 1e-300)
    slope = np.degrees(np.arccos(np.clip(n @ m, -1.0, 1.0))).mean()
    return float(slope), float(np.degrees(np.arccos(np.clip(m[2], -1.0, 1.0))))


def photometric_check(images: Sequence, lights, intensities, side: float, q: float = 1.0):
    """Photometric stereo of a capture: ({"albedo_linear" (3,), "relief_slope_deg",
    "tilt_deg", "albedo_spread", "valid_fraction", "size"}, the albedo map (size, size) with
    mean 1); (None, None) with fewer than 3 images.

    images: K linear (H, W, 3) captures; lights (K, 3) and intensities (K,) in the frame where
    the patch (side `side`, in the plane z = 0, centred) is seen by an orthographic camera on
    +z; q: the factor from that frame's intensities to the capture's (`cli.canonical_lights`:
    a render with albedo rho is the capture with albedo rho * q). The surface points are taken
    on z = 0, as the fit takes them (a relief's height is small against the lights' distance;
    a plane tilted by 8.5 degrees over a 0.6 patch measures 8.2). Cast shadows are detected
    and left out; images over `MAX_SIZE` pixels a side are area-resampled first. The map is the
    per-pixel albedo (channel mean) through a 3 x 3 median (single pixels that photometric stereo
    misreads, at shadow edges, are outliers, not albedo), over its mean; "albedo_spread" is its
    robust half-range, (90th - 10th percentile) / 2."""
    from scipy.ndimage import median_filter

    from drlab.runs.wrinkles.experiment import resample
    from drlab.runs.wrinkles.photometric_stereo import photometric_stereo
    from drlab.scenes.skin_patch import grid_mesh

    if len(images) < 3:
        return None, None
    n = min(int(np.asarray(images[0]).shape[0]), MAX_SIZE)
    imgs = np.stack([resample(np.asarray(a, np.float32), n).numpy() for a in images])
    imgs = imgs.astype(np.float64)
    points = grid_mesh(n, side)[0].reshape(n, n, 3).astype(np.float64)
    args = dict(light_positions=lights, points=points, intensities=intensities, cast_shadows=True)
    normals, rho, valid = photometric_stereo(imgs, **args)
    albedo = []
    for c in range(3):
        _, rho_c, ok = photometric_stereo(imgs[..., c], **args)
        ok = ok & valid
        albedo.append(float(rho_c[ok].mean()) * q if ok.any() else float("nan"))
    slope, tilt = mean_slope_deg(normals, valid)
    amap = median_filter(np.where(valid, rho, np.median(rho[valid]) if valid.any() else 1.0), 3)
    amap = amap / max(float(amap.mean()), 1e-300)
    p10, p90 = np.percentile(amap, [10, 90])
    summary = {
        "albedo_linear": albedo,
        "relief_slope_deg": slope,
        "tilt_deg": tilt,
        "albedo_spread": float((p90 - p10) / 2),
        "valid_fraction": float(valid.mean()),
        "size": n,
    }
    return summary, amap


def remove_albedo_map(ps: Optional[dict]) -> bool:
    """Whether a fit divides the captures by photometric stereo's albedo map (`ps`, from
    `photometric_check`): when it spreads by more than `ALBEDO_SPREAD`, and the patch is not
    tilted past `TILT_WARN_DEG` (then the map holds the tilt's error, not the albedo)."""
    return (
        ps is not None
        and ps["albedo_spread"] > ALBEDO_SPREAD
        and not ps["tilt_deg"] > TILT_WARN_DEG
    )


def divide_albedo_map(images: Sequence, amap: np.ndarray, undo: bool = False) -> list:
    """The captures (H, W, 3) each over the albedo map `amap` (n, n) with mean 1 (resampled to
    H): what they would be with the map's mean albedo everywhere, the uniform albedo the fit's
    patch has; `undo`: times the map instead (a re-render given the capture's albedo back)."""
    import torch

    from drlab.runs.wrinkles.experiment import resample

    h = int(np.asarray(images[0]).shape[0])
    m = resample(torch.as_tensor(amap, dtype=torch.float32), h).numpy().astype(np.float64)
    m = np.maximum(m, 1e-6)[..., None]
    return [
        (np.asarray(a, np.float64) * m if undo else np.asarray(a, np.float64) / m).astype(
            np.float32
        )
        for a in images
    ]


def depth_at_bound(multiplier: float, bounds: tuple) -> Optional[str]:
    """ "lower" / "upper" when the fit's depth multiplier is at an end of its search range
    `bounds` (lo, hi) (within `BOUND_TOLERANCE` of the range, in log scale), else None."""
    lo, hi = np.log(bounds[0]), np.log(bounds[1])
    t = (np.log(max(float(multiplier), 1e-300)) - lo) / (hi - lo)
    return "lower" if t <= BOUND_TOLERANCE else "upper" if t >= 1 - BOUND_TOLERANCE else None


def fit_warnings(
    ps: Optional[dict],
    fit_albedo,
    fit_slope_deg: float,
    bound: Optional[str],
    texture_loss: Optional[float] = None,
) -> list:
    """The one-line warnings of a fit: a final texture loss above `TEXTURE_LOSS_WARN`, its depth
    at a bound of the search (`depth_at_bound`), and where photometric stereo ran (`ps`,
    `photometric_check`), an albedo (3,) or a relief slope (degrees) of the fit that disagree
    with it, and a tilted patch."""
    out = []
    if texture_loss is not None and texture_loss > TEXTURE_LOSS_WARN:
        out.append(
            f"the fit's texture loss is {texture_loss:.3g} (captures of the simulator's and other "
            f"generators' reliefs: 0.02-0.16): the simulator's relief does not reproduce the "
            "capture's texture, and the fitted relief's depth and parameters are not measured "
            "from it"
        )
    if bound is not None:
        what = "shallower than the simulator's smallest (or has none)"
        if bound == "upper":
            what = "deeper than the simulator's largest"
        out.append(
            f"the fitted depth is at the {bound} end of its search range: the capture's relief "
            f"is {what}, so the fitted relief's depth is not measured from it"
        )
    if ps is None:
        return out
    a_ps = float(np.nanmean(ps["albedo_linear"]))
    a_fit = float(np.mean(fit_albedo))
    if np.isfinite(a_ps) and a_ps > 0 and abs(a_fit / a_ps - 1) > ALBEDO_TOLERANCE:
        out.append(
            f"the fitted albedo is {100 * (a_fit / a_ps - 1):+.0f} % off photometric stereo's "
            f"{np.round(ps['albedo_linear'], 3).tolist()} (per pixel, no relief model): the "
            "simulator's relief does not reproduce the capture's shading; summary.json's "
            "photometric_stereo.albedo_linear is the estimate to use"
        )
    s_ps = ps["relief_slope_deg"]
    if np.isfinite(s_ps) and not (
        1 / SLOPE_RATIO <= fit_slope_deg / max(s_ps, 1e-12) <= SLOPE_RATIO
    ):
        out.append(
            f"the fitted relief's mean slope is {fit_slope_deg:.2g} degrees, photometric "
            f"stereo's {s_ps:.2g}: the simulator's relief does not match the capture's"
            + (" (which looks flat)" if s_ps < 0.2 else "")
        )
    if np.isfinite(ps["tilt_deg"]) and ps["tilt_deg"] > TILT_WARN_DEG:
        out.append(
            f"the patch's mean normal is {ps['tilt_deg']:.1f} degrees from +z: the fit assumes "
            "the patch lies in the plane z = 0 of the lights' frame"
        )
    return out
