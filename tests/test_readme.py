"""The README's code runs as written: its Python blocks, the plugin example and the golden-image
example (written as files into a fresh project folder, as a user would copy them)."""

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BLOCK = re.compile(r"```(\w*)\n(.*?)```", re.S)
FILE_HEADER = re.compile(r"#\s*([\w.]+\.(?:py|yaml))\b")


def _blocks():
    return [(lang, body) for lang, body in BLOCK.findall((ROOT / "README.md").read_text())]


def _run(args, cwd, timeout=600):
    env = {**os.environ, "DRLAB_TENSORBOARD": "0"}
    return subprocess.run(args, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)


def test_readme_examples_run(tmp_path):
    files, scripts, commands = {}, [], []
    for lang, body in _blocks():
        first = body.splitlines()[0] if body.strip() else ""
        m = FILE_HEADER.match(first)
        if lang in ("python", "yaml") and m:
            files[m.group(1)] = body
        elif lang == "python":
            scripts.append(body)
        elif lang == "sh":
            commands += [c for c in body.splitlines() if c.startswith("drlab run toy")]
    assert (
        scripts and commands and {"my_losses.py", "conftest.py", "test_my_scene.py"} <= set(files)
    )
    for name, body in files.items():
        (tmp_path / name).write_text(body)
    for k, body in enumerate(scripts):  # the API example, as written
        (tmp_path / f"block{k}.py").write_text(body)
        r = _run([sys.executable, f"block{k}.py"], tmp_path)
        assert r.returncode == 0, f"README python block {k} failed:\n{r.stderr[-3000:]}"
    drlab = str(Path(sys.executable).with_name("drlab"))
    for cmd in commands:  # the plugin example
        r = _run([drlab, *cmd.split()[1:], "steps=5"], tmp_path)
        assert r.returncode == 0, f"{cmd}:\n{r.stderr[-3000:]}"
        out = tmp_path / cmd.split("--out")[1].split()[0]
        assert "my_cubic" in (out / "summary.json").read_text()
    # the golden-image example: written on the first run, compared on the second
    pytest = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "test_my_scene.py"]
    r = _run(pytest, tmp_path)
    assert r.returncode != 0 and "update-goldens" in r.stdout, r.stdout[-2000:]
    r = _run([*pytest, "--update-goldens"], tmp_path)
    assert r.returncode == 0 and (tmp_path / "goldens" / "front.exr").exists(), r.stdout[-2000:]
    r = _run(pytest, tmp_path)
    assert r.returncode == 0, r.stdout[-2000:]
