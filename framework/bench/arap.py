"""ARAP benchmark: framework.arap vs libigl on ~10k / ~40k vertex icospheres.

    drlab bench arap --json FILE [--sizes 5,6] [--iters 2] [--repeats 5] [--dtype float64]
    python -m framework.bench.arap --json FILE

Each case runs in its own subprocess so that its peak memory (VmHWM, reset through
/proc/self/clear_refs after the imports and the mesh build; ru_maxrss as a fallback) is its own.
Times are the minimum (and median) over ``--repeats`` runs; ``forward_s`` is the forward with
autograd recording (requires_grad on vertices and handle positions), ``backward_s`` the
backward of a random linear loss, ``factor_s`` the cold first call minus a warm one (topology
+ factorisation), ``libigl_s`` ``igl.arap_solve`` with ``max_iter = iters`` on the same mesh,
handles and initial guess, ``libigl_precompute_s`` ``igl.arap_precomputation``.
For ``system="sorkine"`` we use ``init="rest"`` so that the work equals libigl's (iters
local/global steps); ``neo3df`` does iters + 1 solves (Algorithm 1). ``--threads`` applies to
torch, BLAS and Dr.Jit alike (the rotation fit is a Dr.Jit kernel), 1 by default like libigl's
serial solve. The top-level ``ratios`` repeat the Sorkine case at the largest size next to the
targets; ``machine`` says where the numbers come from.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

from drlab.framework.errors import DrlabInputError

CASES = [("sorkine", "cotangent"), ("neo3df", "combinatorial"), ("neo3df", "cotangent")]


def _rss_kb(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    return 0


def _case(sub: int, system: str, laplacian: str, iters: int, repeats: int, dtype: str) -> dict:
    import igl
    import numpy as np
    import torch
    import trimesh

    from drlab.framework.geometry.arap import ArapSolver, factorization_count

    dt = getattr(torch, dtype)
    m = trimesh.creation.icosphere(subdivisions=sub)
    V64 = np.ascontiguousarray(m.vertices, dtype=np.float64)
    F64 = np.ascontiguousarray(m.faces, dtype=np.int64)
    # two handle regions: bottom cap fixed, top cap rotated 30 deg about y and shifted
    hid = np.nonzero((V64[:, 2] > 0.9) | (V64[:, 2] < -0.9))[0]
    Hpos = V64[hid].copy()
    top = Hpos[:, 2] > 0
    c, s = np.cos(np.pi / 6), np.sin(np.pi / 6)
    Ry = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    Hpos[top] = Hpos[top] @ Ry.T + np.array([0.3, 0.0, 0.1])
    V = torch.tensor(V64, dtype=dt)
    F = torch.from_numpy(F64)
    H = torch.tensor(Hpos, dtype=dt)
    Wt = torch.randn(V.shape, generator=torch.Generator().manual_seed(0), dtype=dt)
    init = "rest" if system == "sorkine" else "laplacian"

    from drlab.framework.geometry import polar3

    polar3._module(torch.device("cpu"))  # load Dr.Jit (the fused rotation fit) before the window
    try:  # reset the peak-RSS counter so that only the case itself is measured
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        hwm_reset = True
    except OSError:
        hwm_reset = False
    rss0 = _rss_kb("VmRSS")

    n_fac0 = factorization_count()
    t0 = time.perf_counter()
    solver = ArapSolver(F, len(V), torch.from_numpy(hid), laplacian, system, init)
    with torch.no_grad():
        solver.deform(V, H, iters)
    cold = time.perf_counter() - t0

    # libigl, same mesh / handles / initial guess / iterations
    b32 = hid.astype(np.int32)
    U0 = V64.copy()
    U0[hid] = Hpos
    data = igl.ARAPData()
    data.energy = igl.ARAP_ENERGY_TYPE_SPOKES
    data.max_iter = iters
    t0 = time.perf_counter()
    igl.arap_precomputation(V64, F64, 3, b32, data)
    igl_pre = time.perf_counter() - t0

    # interleaved repeats (ours fwd+bwd, ours no-grad fwd, libigl) so that the ratios stay
    # meaningful on a shared, loaded machine; minima are reported
    fwd, bwd, fwd_ng, igl_t = [], [], [], []
    for _ in range(repeats):
        P = V.clone().requires_grad_()
        Hp = H.clone().requires_grad_()
        t0 = time.perf_counter()
        X = solver.deform(P, Hp, iters)
        t1 = time.perf_counter()
        (X * Wt).sum().backward()
        t2 = time.perf_counter()
        fwd.append(t1 - t0)
        bwd.append(t2 - t1)
        del X, P, Hp
        with torch.no_grad():
            t0 = time.perf_counter()
            solver.deform(V, H, iters)
            fwd_ng.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        Uigl = igl.arap_solve(Hpos, data, U0)
        igl_t.append(time.perf_counter() - t0)
    n_fac = factorization_count() - n_fac0
    hwm = _rss_kb("VmHWM") if hwm_reset else 0
    with torch.no_grad():
        X = solver.deform(V, H, iters).double().numpy()
    diag = float(np.linalg.norm(V64.max(0) - V64.min(0)))
    fwd_min = min(fwd)
    out = {
        "verts": int(len(V)),
        "faces": int(len(F64)),
        "handles": int(len(hid)),
        "iters": iters,
        "system": system,
        "laplacian": laplacian,
        "init": init,
        "dtype": dtype,
        "forward_s": fwd_min,
        "forward_median_s": float(np.median(fwd)),
        "forward_nograd_s": min(fwd_ng),
        "backward_s": min(bwd),
        "backward_median_s": float(np.median(bwd)),
        "factor_s": max(cold - min(fwd_ng), 0.0),
        "cold_first_call_s": cold,
        "loadavg_1min": os.getloadavg()[0],
        "cpus": os.cpu_count(),
        "factorizations": n_fac,
        "libigl_s": min(igl_t),
        "libigl_median_s": float(np.median(igl_t)),
        "libigl_precompute_s": igl_pre,
        "forward_over_libigl": fwd_min / min(igl_t),
        "backward_over_forward": min(bwd) / fwd_min,
        # peak RSS of the case above the process's RSS after imports + mesh build (includes
        # the libigl precomputation, which runs inside the window too)
        "peak_mb": (hwm - rss0) / 1024.0 if hwm_reset else None,
        "peak_rss_mb": hwm / 1024.0 if hwm_reset else None,
        "maxrss_process_mb": __import__("resource")
        .getrusage(__import__("resource").RUSAGE_SELF)
        .ru_maxrss
        / 1024.0,
    }
    if system == "sorkine":
        out["max_diff_vs_libigl_over_diag"] = float(np.abs(X - Uigl).max() / diag)
    return out


SYSTEMS, LAPLACIANS = ("sorkine", "neo3df"), ("cotangent", "combinatorial")


def _cases(text: str) -> list:
    """``--cases``: comma-separated SYSTEM:LAPLACIAN pairs, each checked (argparse ``type=``)."""
    out = []
    for spec in str(text).split(","):
        system, _, lap = spec.strip().partition(":")
        if system not in SYSTEMS or lap not in LAPLACIANS:
            raise argparse.ArgumentTypeError(
                f"expected comma-separated SYSTEM:LAPLACIAN (system {'/'.join(SYSTEMS)}, "
                f"laplacian {'/'.join(LAPLACIANS)}), got {spec!r}"
            )
        out.append((system, lap))
    return out


def parse_args(argv):
    """The bench's options, each checked before any case runs (a one-line `DrlabInputError`
    naming it); an unknown option is refused rather than ignored."""
    from drlab.framework.cli.args import ArgumentParser, int_list, int_range

    ap = ArgumentParser(prog="drlab bench arap", description="ARAP benchmark (see its doc).")
    # subdivision 0 has no vertex near the poles (no handles); 8 is ~655k vertices
    ap.add_argument(
        "--sizes",
        type=int_list(1, 8),
        default="5,6",
        help="icosphere subdivisions (5: 10242 v, 6: 40962 v)",
    )
    ap.add_argument(
        "--iters", type=int_range(1, 1000), default=2, help="ARAP local/global iterations"
    )
    ap.add_argument("--repeats", type=int_range(1, 1000), default=5, help="timed calls per case")
    ap.add_argument("--dtype", default="float64", choices=["float32", "float64"])
    ap.add_argument(
        "--threads",
        type=int_range(1, 1024),
        default=1,
        help="torch/BLAS threads per case (1: like libigl's serial solve; on a shared, "
        "loaded machine more OpenMP threads only add barrier waits)",
    )
    ap.add_argument(
        "--cases",
        type=_cases,
        default=",".join(f"{s}:{l}" for s, l in CASES),
        help="comma-separated SYSTEM:LAPLACIAN (system sorkine/neo3df, laplacian "
        "cotangent/combinatorial)",
    )
    ap.add_argument("--json", default=None, help="write the result (JSON) here")
    ap.add_argument("--_case", default=None, help=argparse.SUPPRESS)
    return ap.parse_args(list(argv))


def run(argv: list[str]) -> dict:
    a = parse_args(argv)
    if a._case:
        import torch

        torch.set_num_threads(a.threads)
        sub, system, lap = a._case.split(":")
        return _case(int(sub), system, lap, a.iters, a.repeats, a.dtype)
    try:
        import igl  # noqa: F401
    except ImportError:
        raise DrlabInputError(
            "drlab bench arap compares with libigl, which is not installed: "
            "pip install 'drlab[bench]'"
        ) from None
    cases = []
    env = dict(os.environ)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "DRLAB_THREADS"):
        env[var] = str(a.threads)
    for sub in a.sizes:
        for system, lap in a.cases:
            cmd = [
                sys.executable,
                "-m",
                "drlab.framework.bench.arap",
                "--_case",
                f"{sub}:{system}:{lap}",
                "--iters",
                str(a.iters),
                "--repeats",
                str(a.repeats),
                "--dtype",
                a.dtype,
                "--threads",
                str(a.threads),
            ]
            p = subprocess.run(cmd, capture_output=True, text=True, env=env)
            if p.returncode != 0:
                cases.append(
                    {
                        "subdivisions": sub,
                        "system": system,
                        "laplacian": lap,
                        "error": p.stderr.strip().splitlines()[-1:] or ["failed"],
                    }
                )
                continue
            line = [ln for ln in p.stdout.splitlines() if ln.startswith("{")][-1]
            cases.append(json.loads(line))
    from drlab.framework.bench import machine_info

    sork = [c for c in cases if c.get("system") == "sorkine" and "forward_s" in c]
    big = max(sork, key=lambda c: c["verts"]) if sork else None
    return {
        "bench": "arap",
        "machine": machine_info("torch + Dr.Jit (llvm) on the CPU", a.threads),
        "baseline": "libigl arap_solve (spokes energy), same mesh, handles, guess, iterations",
        "ratios": None
        if big is None
        else {
            "verts": big["verts"],
            "forward_over_libigl": big["forward_over_libigl"],
            "backward_over_forward": big["backward_over_forward"],
            "peak_mb": big["peak_mb"],
            "targets": "forward <= 1.2x libigl, backward <= 1.5x forward, <= 1 GB at 40k v",
        },
        "threads": a.threads,
        "iters": a.iters,
        "repeats": a.repeats,
        "cases": cases,
    }


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    res = run(argv)
    if "--_case" in argv:
        print(json.dumps(res))
        return 0
    if "--json" in argv:
        path = argv[argv.index("--json") + 1]
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with open(path, "w") as f:
            json.dump(res, f, indent=2)
    else:
        print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
