"""Backend selection: libLLVM discovery, the DRLAB_VARIANT override, matched thread counts."""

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
    env = {**os.environ, "DRLAB_VARIANT": "scalar_rgb", "DRLAB_THREADS": "1"}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["scalar_rgb", "1", "1", "1"]
    env = {**os.environ, "DRLAB_VARIANT": "no_such_variant"}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120
    )
    assert out.returncode != 0 and "no_such_variant" in out.stderr
