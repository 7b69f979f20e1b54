"""A fake LeGO run directory for the `drlab lego apply` tests: a small D_S fitted in closed form
and a D_T that adds a known constant offset to it, so every output is known exactly."""

from dataclasses import asdict

import torch


def fake_lego_run(path, fm, offset, style: str = "fake"):
    """`path`/dt.pt (created) whose D_T adds the constant `offset` (3,) (model units) to D_S;
    returns `path`."""
    from drlab.runs.lego.deformation import (
        DeformConfig,
        face_model_digest,
        least_squares_init,
        make_network,
    )

    dcfg = DeformConfig(
        width=32, rank=4, shape_code=8, expr_code=8, hyper_hidden=16, rbf_centres=32
    )
    ds = make_network(fm, dcfg)
    least_squares_init(ds, fm, n_samples=500)
    dt = make_network(fm, dcfg)
    dt.load_state_dict(ds.state_dict())
    with torch.no_grad():
        dt.base_b[-1] += torch.tensor(offset, dtype=torch.float32)
    path.mkdir(parents=True, exist_ok=True)
    blob = {"dt": dt.state_dict(), "ds": ds.state_dict(), "net": asdict(dcfg)}
    torch.save({**blob, "face_model_digest": face_model_digest(fm), "style": style}, path / "dt.pt")
    return path
