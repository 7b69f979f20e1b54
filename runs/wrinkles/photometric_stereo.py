"""Near-light photometric stereo for a skin patch, and normal integration.

Lambertian model under K point lights at known positions P_k with intensities E_k (W/sr):

    I_k(x) = rho / pi * E_k * max(0, n . l_k(x)) / |P_k - x|^2,    l_k = (P_k - x) / |P_k - x|

so y_k = I_k |P_k - x|^2 / E_k = l_k . b with b = rho n / pi. Per pixel, b is the weighted
least-squares solution over the lights that are not shadowed (I_k > `shadow_threshold` times
the pixel's brightest observation; at least 3 lights, otherwise all are used). With
`cast_shadows=True` (real geometry: a relief shadows itself), observations much darker than the
Lambertian prediction are left out too, one per pass, while more than 3 lights remain.
Per-pixel light directions and fall-off are used (near light), all vectorised in torch.

`integrate_normals` turns normals into a height map: Frankot-Chellappa (FFT, periodic) or a
Poisson solve with Neumann boundaries (scipy sparse, non-periodic patches).
"""

from __future__ import annotations

import numpy as np
import torch

from drlab.framework.errors import DrlabInputError


def photometric_stereo(
    images,
    light_positions,
    points,
    intensities=None,
    shadow_threshold: float = 0.05,
    cast_shadows: bool = False,
    shadow_tolerance: float = 0.15,
    return_mask: bool = False,
):
    """Normals and albedo from >= 3 images.

    Args:
        images: (K, H, W) or (K, H, W, C) linear intensities (channels are averaged).
        light_positions: (K, 3) world positions.
        points: (H, W, 3) world position of the surface seen by each pixel.
        intensities: (K,) light intensities (default 1).
        shadow_threshold: observations below this fraction of the pixel's maximum are masked
            (attached shadows and dark cast shadows).
        cast_shadows: also detect cast shadows that are not black (penumbrae, partially
            shadowed pixels): with more than 3 usable lights, each light is left out in turn;
            the light whose removal leaves the most consistent fit of the others, and that is
            more than `shadow_tolerance` (relative) darker than that fit predicts, is dropped
            and the pixel solved again; repeated while more than 3 lights remain. Shadows only
            darken, so only lights darker than predicted are candidates.
        return_mask: also return the (K, H, W) bool mask of the observations used.
    Returns:
        normals (H, W, 3) unit (numpy), albedo (H, W) (numpy, rho of the channel mean), and
        valid (H, W) bool (pixels with >= 3 unshadowed lights) [, used (K, H, W)].
    """
    I = torch.as_tensor(np.asarray(images, dtype=np.float64))
    if I.ndim == 4:
        I = I.mean(-1)
    if I.ndim != 3:
        raise DrlabInputError(
            f"photometric stereo: images must be (K, H, W[, C]), got {tuple(I.shape)}"
        )
    K, H, W = I.shape
    if K < 3:
        raise DrlabInputError(f"photometric stereo needs >= 3 images, got {K}")
    P = torch.as_tensor(np.asarray(light_positions, dtype=np.float64)).reshape(-1, 3)
    if P.shape[0] != K:
        raise DrlabInputError(f"{P.shape[0]} light positions for {K} images")
    X = torch.as_tensor(np.asarray(points, dtype=np.float64))
    if X.shape != (H, W, 3):
        raise DrlabInputError(f"points must be ({H}, {W}, 3), got {tuple(X.shape)}")
    E = (
        torch.ones(K, dtype=torch.float64)
        if intensities is None
        else torch.as_tensor(np.asarray(intensities, dtype=np.float64)).reshape(K)
    )
    d = P[:, None, None, :] - X[None]  # (K, H, W, 3)
    r2 = (d * d).sum(-1)
    L = d / r2.sqrt()[..., None]
    y = I * r2 / E[:, None, None]  # (K, H, W)
    peak = I.max(0).values
    w = (I > shadow_threshold * peak[None]).double()
    nvalid = w.sum(0)
    valid = nvalid >= 3
    w = torch.where(valid[None], w, torch.ones_like(w))
    Lf = L.permute(1, 2, 0, 3).reshape(-1, K, 3)  # (HW, K, 3)
    yf = y.permute(1, 2, 0).reshape(-1, K, 1)
    wf = w.permute(1, 2, 0).reshape(-1, K, 1)

    def solve(wf):
        A = (Lf * wf).transpose(1, 2) @ Lf  # (HW, 3, 3)
        rhs = (Lf * wf).transpose(1, 2) @ yf
        A = A + 1e-12 * torch.eye(3, dtype=A.dtype)
        return torch.linalg.solve(A, rhs)  # (HW, 3, 1)

    b = solve(wf)
    if cast_shadows:
        scale = (yf * wf).sum(1, keepdim=True) / wf.sum(1, keepdim=True).clamp_min(1)
        floor = 0.05 * scale  # relative residuals are taken against at least 5% of the mean
        for _ in range(K - 3):
            n_used = wf.sum(1, keepdim=True)
            if not bool((n_used > 3).any()):
                break
            # leave-one-out: solve without light k, measure how well the others fit and how much
            # darker than predicted light k is; the shadowed light is the one whose removal
            # leaves a consistent fit and that is too dark
            fits, dark = [], []
            for k in range(K):
                wk = wf.clone()
                wk[:, k] = 0.0
                bk = solve(wk)
                pred = (Lf @ bk).clamp_min(0.0)
                r = (yf - pred) / torch.maximum(pred, floor)
                fits.append(((r**2) * wk).sum(1) / wk.sum(1).clamp_min(1))  # (HW, 1)
                dark.append(r[:, k])  # (HW, 1): the removed light's relative residual
            fits = torch.cat(fits, 1)  # (HW, K)
            dark = torch.cat(dark, 1)
            ok = (wf[..., 0] > 0) & (dark < -shadow_tolerance)
            fits = torch.where(ok, fits, torch.full_like(fits, np.inf))
            best = fits.argmin(1, keepdim=True)  # (HW, 1)
            drop = torch.isfinite(fits.gather(1, best)) & (n_used[..., 0] > 3)
            if not bool(drop.any()):
                break
            keep = torch.ones_like(wf[..., 0]).scatter(1, best, 0.0)
            wf = torch.where(drop[..., None], (wf[..., 0] * keep)[..., None], wf)
            b = solve(wf)
    b = b[..., 0].reshape(H, W, 3)
    norm = b.norm(dim=-1)
    n = b / norm.clamp_min(1e-20)[..., None]
    n = torch.where(n[..., 2:3] < 0, -n, n)
    out = (n.numpy(), (np.pi * norm).numpy(), valid.numpy())
    if return_mask:
        out = out + ((wf[..., 0] > 0).reshape(H, W, K).permute(2, 0, 1).numpy(),)
    return out


def angular_error_deg(n_est, n_ref, mask=None) -> np.ndarray:
    """Per-pixel angle (degrees) between unit normal maps (H, W, 3); masked pixels -> nan."""
    a = np.asarray(n_est, np.float64)
    b = np.asarray(n_ref, np.float64)
    c = np.clip(
        np.sum(a * b, -1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1) + 1e-20), -1, 1
    )
    err = np.degrees(np.arccos(c))
    if mask is not None:
        err = np.where(mask, err, np.nan)
    return err


def normals_to_gradients(normals, pixel_size: float = 1.0):
    """Height gradients (dz/dcol, dz/drow) per pixel, in world units per pixel when
    `pixel_size` is the pixel's world size (image convention: rows go towards -y)."""
    n = np.asarray(normals, np.float64)
    nz = np.clip(n[..., 2], 1e-3, None)
    p = -n[..., 0] / nz * pixel_size  # dz/dx per column
    q = n[..., 1] / nz * pixel_size  # dz/drow = -dz/dy
    return p, q


def frankot_chellappa(p, q) -> np.ndarray:
    """Least-squares integrable surface z with dz/dcol ~ p, dz/drow ~ q (periodic, zero mean).
    Uses the spectral symbols of central differences so a periodic central-difference gradient
    field is inverted exactly (up to the constant and the Nyquist modes)."""
    H, W = p.shape
    wx = 2 * np.pi * np.fft.fftfreq(W)[None, :]
    wy = 2 * np.pi * np.fft.fftfreq(H)[:, None]
    sx, sy = 1j * np.sin(wx), 1j * np.sin(wy)
    P, Q = np.fft.fft2(p), np.fft.fft2(q)
    den = np.abs(sx) ** 2 + np.abs(sy) ** 2
    Z = (np.conj(sx) * P + np.conj(sy) * Q) / np.where(den > 1e-12, den, 1.0)
    Z[den <= 1e-12] = 0.0
    return np.real(np.fft.ifft2(Z))


def poisson_integrate(p, q) -> np.ndarray:
    """Least-squares z from forward differences (non-periodic, Neumann), zero mean."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spl

    H, W = p.shape
    idx = np.arange(H * W).reshape(H, W)
    # forward differences: z[r, c+1] - z[r, c] = (p[r,c] + p[r,c+1]) / 2, same for rows
    rows, cols, vals, rhs = [], [], [], []
    a, b = idx[:, :-1].ravel(), idx[:, 1:].ravel()
    gx = 0.5 * (p[:, :-1] + p[:, 1:]).ravel()
    n1 = len(a)
    rows += [np.arange(n1), np.arange(n1)]
    cols += [b, a]
    vals += [np.ones(n1), -np.ones(n1)]
    rhs.append(gx)
    a2, b2 = idx[:-1, :].ravel(), idx[1:, :].ravel()
    gy = 0.5 * (q[:-1, :] + q[1:, :]).ravel()
    n2 = len(a2)
    rows += [n1 + np.arange(n2), n1 + np.arange(n2)]
    cols += [b2, a2]
    vals += [np.ones(n2), -np.ones(n2)]
    rhs.append(gy)
    # pin one pixel to fix the constant (the mean is removed afterwards)
    rows.append(np.array([n1 + n2]))
    cols.append(np.array([0]))
    vals.append(np.array([1.0]))
    rhs.append(np.zeros(1))
    A = sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
        shape=(n1 + n2 + 1, H * W),
    )
    bvec = np.concatenate(rhs)
    z = spl.spsolve((A.T @ A).tocsc(), A.T @ bvec)
    return (z - z.mean()).reshape(H, W)


def integrate_normals(normals, pixel_size: float = 1.0, method: str = "frankot") -> np.ndarray:
    """Height map (H, W), world units (when pixel_size is in world units), zero mean."""
    p, q = normals_to_gradients(normals, pixel_size)
    if method == "frankot":
        return frankot_chellappa(p, q)
    if method == "poisson":
        return poisson_integrate(p, q)
    raise DrlabInputError(f"integration method {method!r}: choose frankot or poisson")
