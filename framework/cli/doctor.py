"""``drlab doctor``: the backend set-up, and a tiny render that must come out right."""

from __future__ import annotations

import time
from typing import Sequence

import numpy as np

from drlab.framework.cli.args import ArgumentParser


def cmd_doctor(argv: Sequence[str]) -> int:
    """Print the backend set-up and render a tiny image; exit 0 when rendering works."""
    ArgumentParser(prog="drlab doctor").parse_args(argv)
    from drlab.framework.render import backend

    info = backend.init()
    import drjit as dr
    import mitsuba as mi
    import torch

    print(f"variant        {info.variant}")
    print(f"libLLVM        {info.llvm_path or '-'} (version {info.llvm_version or '-'})")
    print(f"mitsuba        {mi.__version__}")
    print(f"drjit          {dr.__version__}")
    print(f"torch          {torch.__version__}")
    from drlab.framework.numerics import signature

    num = signature()
    print(f"threads        {info.threads} (Dr.Jit), {torch.get_num_threads()} (torch)")
    pins = ", ".join(f"{k}={v}" for k, v in num.items() if k != "torch_threads" and v)
    cap = torch.backends.cpu.get_cpu_capability()
    npy = {True: "on", False: "off", None: "unknown"}[num.get("numpy_avx512", False)]
    print(
        f"cpu numerics   {pins or 'not pinned (no AVX2)'}; torch kernels {cap}; "
        f"numpy AVX-512 kernels {npy}; torch deterministic algorithms "
        f"{'on' if torch.are_deterministic_algorithms_enabled() else 'off'}"
    )
    if info.variant.startswith("llvm"):
        from drlab.framework.numerics import drjit_llvm_target

        cpu, width = drjit_llvm_target() or ("unknown", 0)
        print(f"dr.jit kernels {cpu}, {width} lanes")
    from drlab.framework.allocator import describe

    print(f"allocator      {describe()}")
    print(f"gpu            {info.gpu or 'none'}")
    t = time.perf_counter()
    import trimesh

    from drlab.framework.render.mesh_renderer import MeshRenderer
    from drlab.framework.render.rigs import front_rig

    sphere = trimesh.creation.icosphere(2, radius=0.5)
    r = MeshRenderer(
        np.asarray(sphere.faces), len(sphere.vertices), front_rig(16), ["mask", "normals"]
    )
    out = r.render(torch.tensor(np.asarray(sphere.vertices), dtype=torch.float32))[0]
    cover = float(out["mask"].mean())
    expected = np.pi * 0.5**2 / (2 * 2.5 * np.tan(np.radians(22.5))) ** 2
    ok = abs(cover - expected) < 0.1
    print(
        f"render         16x16 sphere, coverage {cover:.3f} (expected ~{expected:.3f}), "
        f"{time.perf_counter() - t:.2f} s: {'ok' if ok else 'WRONG'}"
    )
    return 0 if ok else 1
