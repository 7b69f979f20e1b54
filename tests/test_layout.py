"""The package layout: one import root (`drlab`), every package folder installed, and a user's
own `losses.py`, `runs/`, `framework/` and `scenes/` never shadowing drlab's."""

import os
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TOP = {
    "framework": "drlab.framework",
    "scenes": "drlab.scenes",
    "losses": "drlab.losses",
    "runs": "drlab.runs",
}


def test_every_package_folder_is_listed_in_pyproject():
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(cfg["packages"])
    found = {"drlab"}
    for top, name in TOP.items():
        assert cfg["package-dir"][name] == top
        for init in (ROOT / top).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / top)
            found.add(".".join([name, *rel.parts]))
    assert found == listed, f"missing: {sorted(found - listed)}, stale: {sorted(listed - found)}"


def test_framework_holds_nothing_method_specific():
    """Method code lives in runs/NAME/; framework/ modules are named for concepts."""
    names = [p.stem for p in (ROOT / "framework").rglob("*.py")]
    for method in ("lego", "neo3df", "wrinkle", "microgeometry", "lightcal", "photometric"):
        assert not [n for n in names if method in n], method


def test_a_user_project_does_not_shadow_drlab(tmp_path):
    proj = tmp_path / "project"
    for d in ("runs", "framework", "scenes", "runs/out"):
        (proj / d).mkdir(parents=True)
    (proj / "losses.py").write_text("MINE = True\n")
    for d in ("runs", "framework", "scenes"):
        (proj / d / "__init__.py").write_text("MINE = True\n")
    (proj / "runs" / "mine.py").write_text("raise SystemExit('user runs/ module imported')\n")
    script = (
        "import losses, runs, framework, scenes\n"
        "assert losses.MINE and runs.MINE and framework.MINE and scenes.MINE\n"
        "import drlab\n"
        "from drlab import MeshRenderer, builtin_face\n"
        "from drlab.framework.lab.registry import list_experiments, list_losses\n"
        "from drlab.losses.silhouette import soft_iou_loss\n"
        "assert str(drlab.runs.__path__[0]) != str(runs.__path__[0])\n"
        "exps = list_experiments()\n"
        "assert set(exps) >= {'toy', 'lego', 'neo3df', 'wrinkles'} and 'mine' not in exps, exps\n"
        "assert 'soft_iou' in list_losses()\n"
        "assert builtin_face().n_vertices > 1000\n"
        "print('ok')\n"
    )
    env = {**os.environ, "PYTHONPATH": str(proj)}
    r = subprocess.run(
        [sys.executable, "-c", script],
        cwd=proj,
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-2000:]
    drlab_cli = Path(sys.executable).with_name("drlab")
    r = subprocess.run(
        [str(drlab_cli), "run", "toy", "steps=3", "--no-tensorboard", "--out", "runs/out/toy"],
        cwd=proj,
        capture_output=True,
        text=True,
        env=env,
        timeout=180,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert (proj / "runs" / "out" / "toy" / "summary.json").exists()
