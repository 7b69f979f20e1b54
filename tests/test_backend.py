"""Backend selection: libLLVM discovery, the DRLAB_VARIANT override, thread counts, and the
CPU numerics pinned by `import drlab`."""

import os
import subprocess
import sys

import pytest

from drlab.framework.render import backend


def test_find_libllvm_picks_newest_supported(tmp_path, monkeypatch):
    for name in ("libLLVM-14.so.1", "libLLVM-15.so.1", "libLLVM-17.so.1", "libLLVM.so.19.1"):
        (tmp_path / name).write_bytes(b"")
    monkeypatch.delenv("DRJIT_LIBLLVM_PATH", raising=False)
    monkeypatch.setattr(backend, "_LLVM_GLOBS", (str(tmp_path / "libLLVM*.so*"),))
    path, version = backend.find_libllvm()
    assert version == 19 and path.endswith("libLLVM.so.19.1")


def test_missing_libllvm_names_the_package(tmp_path, monkeypatch):
    (tmp_path / "libLLVM-15.so.1").write_bytes(b"")  # too old: aborts on fminimum
    monkeypatch.delenv("DRJIT_LIBLLVM_PATH", raising=False)
    monkeypatch.setattr(backend, "_LLVM_GLOBS", (str(tmp_path / "libLLVM*.so*"),))
    with pytest.raises(backend.BackendError, match="apt-get install -y libllvm19"):
        backend.find_libllvm()


def test_variant_override_and_threads():
    code = (
        "from drlab.framework.render import backend; i = backend.init(); import torch, drjit as dr;"
        "print(i.variant, i.threads, torch.get_num_threads(), dr.thread_count())"
    )
    # Dr.Jit takes DRLAB_THREADS; torch a fixed count (2, or DRLAB_TORCH_THREADS) whatever the
    # machine, so its sums split the same way everywhere (framework/numerics.py)
    env = {**os.environ, "DRLAB_VARIANT": "scalar_rgb", "DRLAB_THREADS": "1"}
    env.pop("DRLAB_TORCH_THREADS", None)
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["scalar_rgb", "1", "2", "1"]
    env["DRLAB_TORCH_THREADS"] = "3"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120
    )
    assert out.stdout.split() == ["scalar_rgb", "1", "3", "1"], out.stderr
    env = {**os.environ, "DRLAB_VARIANT": "no_such_variant"}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120
    )
    assert out.returncode != 0 and "no_such_variant" in out.stderr


_NUMERICS_PROBE = (
    "import drlab, os, torch\n"
    "a = torch.randn(96, 96)\n"
    "b = a @ a\n"
    "print('CAP', torch.backends.cpu.get_cpu_capability(), os.environ.get('MKL_CBWR'))\n"
)


@pytest.mark.skipif(
    not __import__("drlab.framework.numerics").framework.numerics.cpu_has_avx2(),
    reason="CPU numerics are pinned on x86-64 CPUs with AVX2 only",
)
def test_import_drlab_pins_one_cpu_code_path_before_torch_starts():
    """After `import drlab`, MKL runs its cross-vendor reproducibility branch (MKL_VERBOSE shows the
    mode of each call) and ATen its AVX2 loops; a user's own setting is kept."""
    env = {k: v for k, v in os.environ.items() if k not in ("MKL_CBWR", "ATEN_CPU_CAPABILITY")}
    r = subprocess.run(
        [sys.executable, "-c", _NUMERICS_PROBE],
        env=dict(env, MKL_VERBOSE="1"),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert "CAP AVX2 COMPATIBLE" in r.stdout
    gemm = [ln for ln in r.stdout.splitlines() if "SGEMM" in ln]
    assert gemm and all("CNR:COMPATIBLE" in ln for ln in gemm), gemm[:2]
    r = subprocess.run(
        [sys.executable, "-c", _NUMERICS_PROBE],
        env=dict(env, MKL_CBWR="COMPATIBLE", ATEN_CPU_CAPABILITY="default"),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert "CAP DEFAULT COMPATIBLE" in r.stdout, r.stdout + r.stderr
