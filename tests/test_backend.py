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


def _has_cpu_flag(flag: str) -> bool:
    with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
        return any(flag in ln.split() for ln in f if ln.startswith("flags"))


_FACE_PROBE = (
    "{first}from drlab.framework import numerics\n"
    "from drlab.framework.faces.builtin import builtin_face\n"
    "from drlab.runs.lego import deformation as D, experiment as E\n"
    "fm = builtin_face(); cfg = E.LegoConfig()\n"
    "key = D.cache_key(fm, E.deform_config(cfg), E.pretrain_config(cfg))\n"
    "print('FACE', numerics.numpy_avx512(), D.face_model_digest(fm), key)\n"
)

# the built-in face model's digest on the pinned numerics (numpy's AVX2 kernels), by numpy
# release: the same on machines with and without AVX-512 (measured on both kinds of this
# project's machines: 2a6aa032b1fe980d with numpy's AVX-512 kernels on)
PINNED_FACE_DIGEST = {"2.4.6": "c4419877c809948d"}


def _face_probe(first: str, **env_over) -> list:
    env = {k: v for k, v in os.environ.items() if not k.startswith("NPY_")}
    env.update(env_over)
    r = subprocess.run(
        [sys.executable, "-c", _FACE_PROBE.format(first=first)],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    return next(ln for ln in r.stdout.splitlines() if ln.startswith("FACE")).split()[1:]


@pytest.mark.skipif(
    not __import__("drlab.framework.numerics").framework.numerics.cpu_has_avx2(),
    reason="CPU numerics are pinned on x86-64 CPUs with AVX2 only",
)
def test_import_drlab_turns_numpys_avx512_kernels_off_so_the_face_model_is_the_same_everywhere():
    """numpy's SIMD exp/sin differ in the last bit between its AVX-512 and AVX2 kernels, and the
    built-in face model is generated by numpy: `import drlab` first switches the AVX-512 ones off,
    so the face model (and D_S trained on it) is bit-identical on both kinds of machine. With
    numpy imported first they stay on; the signature then says so and the D_S cache key differs
    (on an AVX-512 machine), so the two never share a cached network."""
    import numpy

    avx512, digest, key = _face_probe("import drlab\n")
    assert avx512 == "False"
    assert numpy.__version__ in PINNED_FACE_DIGEST, (
        f"numpy {numpy.__version__}: no pinned face digest recorded; check it on an AVX2 and an "
        "AVX-512 machine and add it (scripts/constraints.txt pins the release CI uses)"
    )
    assert digest == PINNED_FACE_DIGEST[numpy.__version__]
    on, digest_on, key_on = _face_probe("import numpy\nimport drlab\n")
    assert on == str(_has_cpu_flag("avx512f"))
    assert (key_on != key) == _has_cpu_flag("avx512f")
    assert (digest_on != digest) == _has_cpu_flag("avx512f")
    # the user's own choice of numpy's kernels is kept
    mine, _, _ = _face_probe("import drlab\n", NPY_ENABLE_CPU_FEATURES="")
    assert mine == str(_has_cpu_flag("avx512f"))


def test_import_drlab_after_numpy_or_torch_says_the_pins_missed_them():
    """The pins are read when numpy and torch start, so a script that imported either before
    drlab runs unpinned: one warning at `import drlab` names them (on AVX2 machines, where
    there is something to pin); importing drlab first is silent."""
    from drlab.framework.numerics import cpu_has_avx2

    def stderr(code):
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        return r.stderr

    late = stderr("import numpy\nimport torch\nimport drlab\n")
    assert ("imported after numpy and torch" in late) == cpu_has_avx2(), late
    assert "imported after" not in stderr("import drlab\nimport numpy\nimport torch\n")


def test_numpy_avx512_targets_follow_numpys_names():
    from drlab.framework.numerics import numpy_avx512_targets

    assert numpy_avx512_targets("2.4.6") == "X86_V4 AVX512_ICL AVX512_SPR"
    assert numpy_avx512_targets("2.5.0") == "X86_V4 AVX512_ICL AVX512_SPR"
    old = numpy_avx512_targets("2.2.6").split()
    assert old[0] == "AVX512F" and "AVX512_SKX" in old and "AVX512_SPR" not in old
    assert numpy_avx512_targets("2.3.5").split() == old + ["AVX512_SPR"]
    assert numpy_avx512_targets("1.26.4").split() == old
    assert numpy_avx512_targets("dev") is None


_TARGET_PROBE = (
    "import drlab\n"
    "from drlab.framework.render import backend\n"
    "backend.init()\n"
    "from drlab.framework import numerics\n"
    "import numpy as np, torch\n"
    "from drlab.framework.faces.builtin import builtin_face\n"
    "from drlab.framework.render.mesh_renderer import MeshRenderer\n"
    "from drlab.framework.render.rigs import front_rig\n"
    "fm = builtin_face()\n"
    "r = MeshRenderer(fm.faces, fm.n_vertices, front_rig(48), ['normals', 'mask'])\n"
    "o = r.render(fm.template.float(), seed=1)[0]\n"
    "np.save({out!r}, o['normals'].numpy())\n"
    "print('TARGET', *numerics.drjit_llvm_target())\n"
)


@pytest.mark.skipif(
    not __import__("drlab.framework.numerics").framework.numerics.cpu_has_avx2(),
    reason="Dr.Jit's LLVM target is pinned on x86-64 CPUs with AVX2 only",
)
def test_drjit_kernels_target_one_cpu_on_every_avx2_machine(tmp_path):
    """`backend.init` points Dr.Jit's LLVM backend at haswell / AVX2 / 8 lanes whatever the host
    (an AVX-512 host would compile 16-lane kernels, whose renders differ in the last bits);
    DRLAB_LLVM_TARGET=host keeps the host's target, and both render the same image up to float
    rounding."""
    import numpy as np

    def probe(name, **env_over):
        env = {k: v for k, v in os.environ.items() if k != "DRLAB_LLVM_TARGET"}
        env.update(env_over, DRLAB_VARIANT="llvm_ad_rgb")
        out = tmp_path / f"{name}.npy"
        r = subprocess.run(
            [sys.executable, "-c", _TARGET_PROBE.format(out=str(out))],
            env=env,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert r.returncode == 0, r.stderr
        line = next(ln for ln in r.stdout.splitlines() if ln.startswith("TARGET"))
        return line.split()[1:], np.load(out)

    target, pinned = probe("pinned")
    assert target == ["haswell", "8"]
    host_target, host = probe("host", DRLAB_LLVM_TARGET="host")
    assert host_target[1] == ("16" if _has_cpu_flag("avx512f") else "8")
    assert host_target[0] != "haswell" or not _has_cpu_flag("avx512f")
    assert np.abs(pinned).max() > 0.5  # a real normals image
    np.testing.assert_allclose(pinned, host, atol=1e-5)
    # the Dr.Jit-only path (ARAP's rotation fit, no Mitsuba variant) gets the same target
    code = (
        "import drlab\nfrom drlab.framework.render import backend\nbackend.drjit_only()\n"
        "from drlab.framework import numerics\nprint('TARGET', *numerics.drjit_llvm_target())"
    )
    env = {k: v for k, v in os.environ.items() if k != "DRLAB_LLVM_TARGET"}
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert "TARGET haswell 8" in r.stdout, r.stdout + r.stderr


def test_torch_deterministic_mode_is_on_after_init_and_named_in_keys_only_when_off(monkeypatch):
    """`backend.init` turns torch's deterministic algorithms on for CPU work (`pin_torch`);
    ``DRLAB_TORCH_DETERMINISTIC=0`` leaves them as they are and is named in the numerics
    signature (cache keys), which otherwise keeps its earlier form."""
    import torch

    from drlab.framework import numerics
    from drlab.framework.render.backend import init

    if init().variant.startswith("llvm"):
        assert torch.are_deterministic_algorithms_enabled()
    assert "torch_deterministic" not in numerics.signature()
    monkeypatch.setenv("DRLAB_TORCH_DETERMINISTIC", "0")
    assert numerics.signature()["torch_deterministic"] is False
    r = subprocess.run(
        [
            sys.executable,
            "-c",
            "import drlab, torch\nfrom drlab.framework.render.backend import init\ninit()\n"
            "print('DET', torch.are_deterministic_algorithms_enabled())",
        ],
        env=dict(os.environ, DRLAB_TORCH_DETERMINISTIC="0"),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert "DET False" in r.stdout, r.stdout + r.stderr


def test_deterministic_mode_without_importing_inductor_and_inductor_told_when_it_loads():
    """`pin_torch` turns the deterministic mode on (warn-only) without importing
    ``torch._inductor`` (1.15 s of every drlab process), and inductor, imported afterwards,
    reads the same setting; in a process that had inductor loaded already its flag is set
    directly."""
    code = (
        "import sys, drlab, torch\n"
        "from drlab.framework import numerics\n"
        "pre = sys.argv[1] == 'pre'\n"
        "if pre:\n"
        "    import torch._inductor.config\n"
        "numerics.pin_torch()\n"
        "print('LOADED', 'torch._inductor' in sys.modules)\n"
        "print('DET', torch.are_deterministic_algorithms_enabled(),"
        " torch.is_deterministic_algorithms_warn_only_enabled())\n"
        "import torch._inductor.config as c\n"
        "print('IND', c.deterministic)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "TORCHINDUCTOR_DETERMINISTIC"}
    for when, loaded in (("post", "False"), ("pre", "True")):
        r = subprocess.run(
            [sys.executable, "-c", code, when],
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert r.returncode == 0, r.stderr
        assert f"LOADED {loaded}" in r.stdout, (when, r.stdout)
        assert "DET True True" in r.stdout, (when, r.stdout)
        assert "IND True" in r.stdout, (when, r.stdout)
