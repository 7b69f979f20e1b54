"""Plugins from a researcher's own files: enum configs, name clashes with the built-ins and with
each other, a plugin loaded twice, broken plugins and entry points, unknown scene names."""

import json
import os
import textwrap
from pathlib import Path

import pytest

from drlab.framework.testing import run_drlab

ROOT = Path(__file__).resolve().parent.parent

ENUM_EXP = '''
import enum
from dataclasses import dataclass
from drlab import experiment

class Mode(enum.Enum):
    fast = 1
    slow = 2

@dataclass
class Cfg:
    seed: int = 0
    quick: bool = False
    mode: Mode = Mode.fast
    """How to run."""
    scene: str = "hierarchical_face"
    """Registered scene."""

@experiment("NAME", config=Cfg)
def run_it(cfg, run):
    run.log_scalars(0, {"x": 1.0})
    return {"mode": cfg.mode.name}
'''


PLAIN_EXP = ENUM_EXP.replace("mode: Mode = Mode.fast", 'mode: str = "fast"').replace(
    "cfg.mode.name", "cfg.mode"
)


def _drlab(args, cwd=ROOT, env=None):
    return run_drlab(args, cwd=cwd, env={"DRLAB_TENSORBOARD": "0", **(env or {})})


def _write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(textwrap.dedent(text))
    return path


def _refused(r, out: Path, *words) -> None:
    """Exit 2, one line on stderr holding `words`, and no run directory."""
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])
    assert not out.exists()


def test_enum_config_key_runs_resumes_and_is_documented(tmp_path):
    plug = _write(tmp_path / "enum_exp.py", ENUM_EXP.replace("NAME", "enum_exp"))
    out = tmp_path / "r"
    r = _drlab(["run", "enum_exp", "--plugin", str(plug), "mode=slow", "--out", str(out)])
    assert r.returncode == 0, r.stderr
    assert "mode: slow" in (out / "config.yaml").read_text()
    assert json.loads((out / "summary.json").read_text()) == {"mode": "slow"}
    r = _drlab(["run", "--plugin", str(plug), "--resume", str(out)])
    assert r.returncode == 0 and "already done" in r.stdout, r.stderr
    r = _drlab(["run", "enum_exp", "--plugin", str(plug), "--help"])
    assert "mode  = 'fast'" in r.stdout, r.stdout


def test_unknown_scene_name_refused_before_writing(tmp_path):
    plug = _write(tmp_path / "scene_exp.py", PLAIN_EXP.replace("NAME", "scene_exp"))
    out = tmp_path / "r"
    r = _drlab(["run", "scene_exp", "--plugin", str(plug), "scene=nope", "--out", str(out)])
    _refused(r, out, "scene", "'nope'", "hierarchical_face")


def test_plugin_cannot_shadow_a_builtin_name(tmp_path):
    """A plugin registering a built-in name is refused (it used to replace the built-in toy
    experiment silently, or break the built-in module that registered the name later)."""
    cases = {
        "loss": ("from drlab import register_loss as reg", "toy_mse", "drlab.runs.toy"),
        "scene": ("from drlab import register_scene as reg", "hierarchical_face", "drlab.scenes"),
    }
    for kind, (imp, name, owner) in cases.items():
        plug = _write(tmp_path / f"{kind}.py", f"{imp}\n@reg('{name}')\ndef f(*a):\n    return 0\n")
        out = tmp_path / kind
        r = _drlab(["run", "toy", "--plugin", str(plug), "steps=1", "--out", str(out)])
        _refused(r, out, str(plug), f"{kind} '{name}'", owner)
    plug = _write(tmp_path / "exp.py", PLAIN_EXP.replace("NAME", "toy"))
    out = tmp_path / "exp"
    r = _drlab(["run", "toy", "--plugin", str(plug), "--out", str(out)])
    _refused(r, out, str(plug), "experiment 'toy'", "drlab.runs.toy")


def test_plugin_may_replace_a_builtin_when_it_says_so(tmp_path):
    plug = _write(
        tmp_path / "rep.py",
        """
        from drlab import register_loss

        @register_loss("toy_l1", replace=True)
        def toy_l1(pred, target):
            return (pred - target).abs().mean() * 0 + 7.0
        """,
    )
    out = tmp_path / "r"
    r = _drlab(
        ["run", "toy", "--plugin", str(plug), "steps=1", "losses.toy_l1=1", "--out", str(out)]
    )
    assert r.returncode == 0, r.stderr
    rec = json.loads((out / "metrics.jsonl").read_text().splitlines()[0])
    assert abs(rec["loss/toy_l1"] - 7.0) < 1e-6


def test_an_experiment_may_replace_a_builtin_when_it_says_so(tmp_path):
    """`@experiment("toy", ..., replace=True)`: the refusal of a clash tells the user to pass
    replace=True, which `@experiment` did not accept (a TypeError)."""
    plug = _write(
        tmp_path / "mytoy.py",
        PLAIN_EXP.replace(
            '@experiment("NAME", config=Cfg)', '@experiment("toy", config=Cfg, replace=True)'
        ),
    )
    out = tmp_path / "r"
    r = _drlab(["run", "toy", "--plugin", str(plug), "--out", str(out)])
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "summary.json").read_text()) == {"mode": "fast"}


def test_a_check_hook_that_raises_is_one_line(tmp_path):
    """An experiment's `check=` that meets a missing file through open() (FileNotFoundError,
    not DrlabInputError): one line, exit 2, no run directory (a 15-line traceback, exit 1)."""
    plug = _write(
        tmp_path / "chk.py",
        PLAIN_EXP.replace("NAME", "chk_exp")
        .replace(
            "from drlab import experiment",
            "from drlab import experiment\n\ndef chk(cfg):\n    open('/nonexistent/mesh.obj')\n",
        )
        .replace("config=Cfg)", "config=Cfg, check=chk)"),
    )
    out = tmp_path / "r"
    r = _drlab(["run", "chk_exp", "--plugin", str(plug), "--out", str(out)])
    _refused(
        r, out, "chk_exp: the config's check failed: FileNotFoundError", "/nonexistent/mesh.obj"
    )


def test_two_plugins_registering_one_experiment_name_clash(tmp_path):
    """Two files (even of the same file name) defining experiment `dup`: the second is refused
    naming the first file (it used to replace it silently)."""
    a = _write(tmp_path / "a" / "mine.py", PLAIN_EXP.replace("NAME", "dup"))
    b = _write(tmp_path / "b" / "mine.py", PLAIN_EXP.replace("NAME", "dup").replace("fast", "f2"))
    c = _write(tmp_path / "c" / "other.py", PLAIN_EXP.replace("NAME", "dup"))
    for second in (b, c):
        out = tmp_path / f"out_{second.parent.name}"
        r = _drlab(["run", "dup", "--plugin", str(a), "--plugin", str(second), "--out", str(out)])
        _refused(r, out, f"plugin {second}", "experiment 'dup'", str(a))


def test_same_plugin_given_twice_runs_once(tmp_path):
    log = tmp_path / "imports.txt"
    plug = _write(
        tmp_path / "once.py",
        f"""
        from drlab import register_loss
        with open({str(log)!r}, "a") as f:
            f.write("x")

        @register_loss("once_loss")
        def once_loss(pred, target):
            return (pred - target).abs().mean()
        """,
    )
    args = ["--plugin", "once.py", "--plugin", str(plug), "--plugin", "./once.py"]
    r = _drlab(["run", "toy", *args, "steps=1", "--out", str(tmp_path / "r")], cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert log.read_text() == "x"
    # and as a module name beside its file's path (it ran twice and clashed with itself)
    env = {"PYTHONPATH": str(tmp_path)}
    for args in (
        ["--plugin", "once", "--plugin", "once.py"],
        ["--plugin", "once.py", "--plugin", "once"],
    ):
        log.write_text("")
        out = tmp_path / f"m{args[1]}"
        r = _drlab(["run", "toy", *args, "steps=1", "--out", str(out)], cwd=tmp_path, env=env)
        assert r.returncode == 0, r.stderr
        assert log.read_text() == "x", args


def test_broken_plugins_are_one_line(tmp_path):
    bad = _write(tmp_path / "bad.py", 'raise ValueError("first line\\nsecond line")\n')
    out = tmp_path / "r"
    r = _drlab(["run", "toy", "--plugin", str(bad), "--out", str(out)])
    _refused(r, out, f"plugin {bad}", "ValueError: first line second line")
    syn = _write(tmp_path / "syn.py", "def f(:\n")
    r = _drlab(["run", "toy", "--plugin", str(syn), "--out", str(out)])
    _refused(r, out, f"plugin {syn}", "SyntaxError")
    r = _drlab(["run", "toy", "--plugin", str(tmp_path / "missing.py"), "--out", str(out)])
    _refused(r, out, "missing.py", "no such file")
    for code in ("0", '"done"'):  # a script's sys.exit: was exit 0 and nothing said, or exit 1
        ex = _write(tmp_path / "ex.py", f"import sys\nsys.exit({code})\n")
        r = _drlab(["run", "toy", "--plugin", str(ex), "--out", str(out)])
        _refused(r, out, f"plugin {ex}", f"called sys.exit({code.replace(chr(34), chr(39))})")


def test_plugin_registering_nothing_warns(tmp_path):
    plug = _write(tmp_path / "empty.py", "X = 1\n")
    r = _drlab(["run", "toy", "--plugin", str(plug), "steps=1", "--out", str(tmp_path / "r")])
    assert r.returncode == 0, r.stderr
    assert f"plugin {plug} registered no loss, scene or experiment" in r.stderr


def test_broken_and_clashing_entry_points_warn(tmp_path):
    site = tmp_path / "site"
    _write(site / "ep_ok" / "__init__.py", "def f(pred, target):\n    return 0\n")
    di = site / "ep_demo-0.1.dist-info"
    _write(di / "METADATA", "Metadata-Version: 2.1\nName: ep-demo\nVersion: 0.1\n")
    _write(
        di / "entry_points.txt",
        "[drlab.losses]\nghost = no_such_module_xyz:f\ntoy_mse = ep_ok:f\n",
    )
    env = {"PYTHONPATH": os.pathsep.join([str(site), str(ROOT)])}
    out = tmp_path / "r"
    r = _drlab(["run", "toy", "losses.ext_none=1", "--out", str(out)], env=env)
    assert r.returncode == 2 and not out.exists(), r.stderr
    warn = [ln for ln in r.stderr.splitlines() if "warning" in ln]
    assert any("drlab.losses:ghost" in w and "no_such_module_xyz" in w for w in warn), warn
    assert any("drlab.losses:toy_mse" in w and "already registered" in w for w in warn), warn


def test_resume_without_the_plugin_says_so(tmp_path):
    """A plugin's run resumed without its plugin: one line saying a plugin is needed, not a
    failed import of a `drlab.runs.NAME` package that never existed."""
    plug = _write(tmp_path / "mine.py", PLAIN_EXP.replace("NAME", "mine_exp"))
    out = tmp_path / "r"
    r = _drlab(["run", "mine_exp", "--plugin", str(plug), "--out", str(out)])
    assert r.returncode == 0, r.stderr
    info = json.loads((out / "run.json").read_text())
    assert info["plugins"] == [{"plugin": str(plug.resolve()), "sha256": _sha(plug)}]
    r = _drlab(["run", "--resume", str(out)])  # run.json names the plugin: loaded again
    assert r.returncode == 0 and "already done" in r.stdout, r.stderr
    del info["plugins"]  # a run directory written before run.json recorded its plugins
    (out / "run.json").write_text(json.dumps(info))
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    r = _drlab(["run", "--resume", str(out)])
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "unknown experiment 'mine_exp'" in r.stderr and "--plugin" in r.stderr
    assert "failed to import" not in r.stderr
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before


def _sha(path: Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


REPLACE_L1 = """
from drlab import register_loss

@register_loss("toy_l1", replace=True)
def toy_l1(pred, target):
    return (pred - target).abs().mean() * 0 + VALUE
"""


def test_resume_runs_with_the_plugins_the_run_was_started_with(tmp_path):
    """A run with a plugin that replaces a built-in loss, resumed without --plugin: the resumed
    steps use the plugin's loss again (run.json records it), not drlab's own under its name."""
    plug = _write(tmp_path / "rep.py", REPLACE_L1.replace("VALUE", "7.0"))
    out = tmp_path / "r"
    args = ["run", "toy", "--plugin", str(plug), "steps=2", "losses.toy_l1=1", "--out", str(out)]
    assert _drlab(args).returncode == 0
    r = _drlab(["run", "--resume", str(out), "steps=5"])  # no --plugin: run.json's is loaded
    assert r.returncode == 0, r.stderr
    recs = [json.loads(ln) for ln in (out / "metrics.jsonl").read_text().splitlines()]
    l1 = [rec["loss/toy_l1"] for rec in recs if "loss/toy_l1" in rec]
    assert len(l1) == 5 and all(abs(v - 7.0) < 1e-6 for v in l1), l1


def test_resume_refuses_a_plugin_that_is_gone_and_warns_on_a_changed_one(tmp_path):
    plug = _write(tmp_path / "rep.py", REPLACE_L1.replace("VALUE", "7.0"))
    out = tmp_path / "r"
    args = ["run", "toy", "--plugin", str(plug), "steps=2", "losses.toy_l1=1", "--out", str(out)]
    assert _drlab(args).returncode == 0
    moved = plug.rename(tmp_path / "elsewhere.py")
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    r = _drlab(["run", "--resume", str(out), "steps=3"])
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert str(plug.resolve()) in r.stderr and "no longer exists" in r.stderr, r.stderr
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    _write(plug, REPLACE_L1.replace("VALUE", "9.0"))
    moved.unlink()
    r = _drlab(["run", "--resume", str(out), "steps=3"])
    assert r.returncode == 0, r.stderr
    assert "changed since the run started" in r.stderr, r.stderr
    last = json.loads((out / "metrics.jsonl").read_text().splitlines()[-1])
    assert abs(last["loss/toy_l1"] - 9.0) < 1e-6, last


def test_a_summary_with_nan_or_inf_warns_naming_the_keys(tmp_path):
    """An experiment whose summary holds NaN / inf finishes (status done), with one warning
    naming the keys: a sweep reads such a metric as missing, which used to go unsaid."""
    plug = _write(
        tmp_path / "nanexp.py",
        textwrap.dedent(
            """
            from dataclasses import dataclass
            from drlab import experiment

            @dataclass
            class C:
                seed: int = 0
                quick: bool = False

            @experiment("nan_summary", config=C)
            def run(cfg, run):
                return {"metric": float("nan"), "nested": {"ok": 1.0, "bad": [1.0, float("inf")]}}
            """
        ),
    )
    r = _drlab(["run", "nan_summary", "--plugin", str(plug), "--out", str(tmp_path / "r")])
    assert r.returncode == 0, r.stderr
    warn = [ln for ln in r.stderr.splitlines() if "non-finite" in ln]
    assert len(warn) == 1 and "metric=nan" in warn[0] and "nested.bad.1=inf" in warn[0], r.stderr


WRONG_LOSSES = """
from drlab.framework.lab.registry import register_loss

@register_loss("one_arg")
def one_arg(a):
    return a.abs().mean()

@register_loss("two_args")
def two_args(pred, target):
    return ((pred - target) ** 2).mean()

class Prepared:
    def __call__(self, pred, target):
        return ((pred - target) ** 2).mean()

    def prepare(self, target, scale):  # wrong: the fit calls prepare(target)
        return lambda pred: ((pred - target) ** 2).mean() * scale

register_loss("bad_prepared")(Prepared())
"""


def test_a_loss_that_cannot_be_called_as_the_experiment_calls_it_is_refused(tmp_path):
    """Each experiment declares how it calls its losses (`loss_args`); a user's loss with
    another signature is refused before the run directory exists, naming the key and the
    signature (it failed at the first step, after the run directory was written)."""
    plug = _write(tmp_path / "losses_plug.py", WRONG_LOSSES)
    cases = [
        (["toy", "losses={one_arg:1}"], ["losses.one_arg", "one_arg(a)", "(pred, target)"]),
        (["lego", "--quick", "losses.two_args=1"], ["losses.two_args", "(terms)"]),
        (["neo3df", "--quick", "joint_losses.one_arg=1"], ["joint_losses.one_arg"]),
        (["wrinkles", "--quick", "losses.bad_prepared=1"], ["bad_prepared", "prepare(target)"]),
    ]
    for i, (args, words) in enumerate(cases):
        out = tmp_path / f"r{i}"
        r = _drlab(["run", *args, "--plugin", str(plug), "--out", str(out)])
        _refused(r, out, *words)
    # a zero weight is not called, so not judged; a loss with the experiment's signature runs
    out = tmp_path / "ok"
    r = _drlab(
        ["run", "toy", "losses={one_arg:0,two_args:1,toy_mse:0}", "steps=2", "--plugin", str(plug)]
        + ["--out", str(out)]
    )
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "summary.json").read_text())["losses"] == ["two_args"]
    # a sweep whose grid gives such a loss a weight is refused before any trial runs
    spec = _write(
        tmp_path / "spec.yaml",
        """
        experiment: toy
        overrides: {steps: 2}
        grid: {losses.one_arg: [0.0, 0.5]}
        """,
    )
    out = tmp_path / "sweep"
    r = _drlab(["sweep", str(spec), "--plugin", str(plug), "--out", str(out)])
    _refused(r, out, "losses.one_arg=0.5", "one_arg(a)")


FAILING_EXP = """
from dataclasses import dataclass
from drlab import experiment
from drlab.framework.errors import DrlabInputError

@dataclass
class Cfg:
    seed: int = 0
    quick: bool = False
    mode: str = "input"
    \"\"\"How to fail.\"\"\"

@experiment("failing_exp", config=Cfg)
def run_it(cfg, run):
    for step in run.steps(0, 3):
        run.log_scalars(step, {"x": 1.0})
        if step == 1:
            if cfg.mode == "input":
                raise DrlabInputError("a file the experiment reads is bad")
            raise SystemExit(3)
    return {}
"""


def test_an_experiment_failing_after_its_directory_exists_exits_1(tmp_path):
    """Exit 2 promises "bad input, nothing written": an input error an experiment raises while
    it runs (its directory written) gave 2, and SystemExit(3) gave 3, outside the documented
    codes. Both are failed runs now: exit 1, status failed."""
    plug = _write(tmp_path / "failing_exp.py", FAILING_EXP)
    for mode in ("input", "exit"):
        out = tmp_path / mode
        r = _drlab(["run", "failing_exp", "--plugin", str(plug), f"mode={mode}", "--out", str(out)])
        assert r.returncode == 1, (mode, r.returncode, r.stderr)
        assert (out / "status").read_text().startswith("failed")


FILE_EXP = '''
from dataclasses import dataclass
from drlab import experiment

@dataclass
class Cfg:
    seed: int = 0
    quick: bool = False
    steps: int = 2
    data: str = ""
    """A file the run reads."""

@experiment("file_exp", config=Cfg)
def run_it(cfg, run):
    text = open(cfg.data).read()
    for s in run.steps(0, cfg.steps):
        run.log_scalars(s, {"n": float(len(text))})
        run.checkpoint(s, {"s": s})
    return {"n": len(text)}
'''


def test_resume_refuses_an_input_file_that_changed(tmp_path):
    """A run's input file (a config value naming a file) edited before a resume: refused in
    one line naming the key and the file, nothing changed (the resumed steps would have learned
    from another file: a LeGO run mixed two exemplars' styles and said nothing); unchanged, or
    pointed at another file by an override, the resume runs."""
    plug = _write(tmp_path / "fexp.py", FILE_EXP)
    data = tmp_path / "data.txt"
    data.write_text("abc")
    out = tmp_path / "r"
    r = _drlab(["run", "file_exp", "--plugin", str(plug), f"data={data}", "--out", str(out)])
    assert r.returncode == 0, r.stderr
    info = json.loads((out / "run.json").read_text())
    assert info["inputs"]["data"]["path"] == str(data.resolve())
    data.write_text("abcdef")
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    r = _drlab(["run", "--resume", str(out), "steps=3"])
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert f"data's file {data.resolve()} changed since the run started" in r.stderr
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    other = tmp_path / "other.txt"
    other.write_text("xyzw")
    r = _drlab(["run", "--resume", str(out), "steps=3", f"data={other}"])
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "run.json").read_text())["inputs"]["data"]["path"] == str(other)


@pytest.mark.parametrize("name", ["p51.dot", ""])
def test_a_loss_name_the_command_line_cannot_set_is_refused(tmp_path, name):
    """A dotted name registered but could not be set (losses.p51.dot=1 is a nested key, and
    the message said the key was unknown); "" silently registered the function's own name."""
    plug = _write(
        tmp_path / "dot.py",
        f'from drlab import register_loss\n\n@register_loss("{name}")\n'
        "def e(pred, target):\n    return (pred - target).abs().mean()\n",
    )
    out = tmp_path / "r"
    r = _drlab(["run", "toy", "--plugin", str(plug), "--out", str(out)])
    _refused(r, out, f"plugin {plug}", f"loss name {name!r}: use letters")


def test_resume_from_another_directory_says_where_the_run_started(tmp_path):
    """A config with a relative file path, resumed from another directory: the experiment's
    check cannot find the file, and the one line says where the run was started."""
    check = (
        "import os\nfrom drlab import experiment\n"
        "from drlab.framework.errors import DrlabInputError\n\n"
        "def chk(cfg):\n    if not os.path.isfile(cfg.data):\n"
        "        raise DrlabInputError(f'data={cfg.data}: file not found')\n"
    )
    exp = FILE_EXP.replace("from drlab import experiment", check)
    exp = exp.replace("config=Cfg)", "config=Cfg, check=chk)").replace('"file_exp"', '"rel_exp"')
    plug = _write(tmp_path / "rexp.py", exp)
    (tmp_path / "data.txt").write_text("abc")
    out = tmp_path / "r"
    args = ["run", "rel_exp", "--plugin", str(plug), "data=data.txt", "--out", str(out)]
    assert _drlab(args, cwd=tmp_path).returncode == 0
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    r = _drlab(["run", "--resume", str(out), "steps=3"], cwd=elsewhere)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "data=data.txt: file not found" in r.stderr
    assert f"the run was started in {tmp_path}" in r.stderr
    assert _drlab(["run", "--resume", str(out), "steps=3"], cwd=tmp_path).returncode == 0


def test_resume_warns_when_a_package_plugins_code_changed(tmp_path):
    """A plugin given as a package folder is hashed by its .py files (only single files were):
    its code changed before a resume warns, as a file's does."""
    pkg = tmp_path / "mypkg"
    _write(pkg / "__init__.py", "from . import losses\n")
    _write(pkg / "losses.py", REPLACE_L1.replace("VALUE", "7.0"))
    out = tmp_path / "r"
    args = ["run", "toy", "--plugin", str(pkg), "steps=2", "losses.toy_l1=1", "--out", str(out)]
    assert _drlab(args).returncode == 0
    rec = json.loads((out / "run.json").read_text())["plugins"][0]
    assert rec["plugin"] == str(pkg.resolve()) and rec["sha256"]
    _write(pkg / "losses.py", REPLACE_L1.replace("VALUE", "9.0"))
    r = _drlab(["run", "--resume", str(out), "steps=3"])
    assert r.returncode == 0 and "changed since the run started" in r.stderr, r.stderr


@pytest.mark.parametrize(
    "flags, words",
    [
        ('{"--mode2": "nope"}', "flag --mode2 sets 'nope', which is not a key of Cfg"),
        ('{"--out": "mode"}', "flag --out is drlab run's own"),
    ],
)
def test_experiment_flags_are_checked(tmp_path, flags, words):
    """A flag naming no config key, or one of drlab run's own, was accepted (and --help
    advertised a flag that failed when used, naming a key the user never typed)."""
    plug = _write(
        tmp_path / "fl.py",
        PLAIN_EXP.replace("NAME", "fl_exp").replace("config=Cfg)", f"config=Cfg, flags={flags})"),
    )
    out = tmp_path / "r"
    r = _drlab(["run", "fl_exp", "--plugin", str(plug), "--out", str(out)])
    _refused(r, out, f"plugin {plug}", words)


def test_a_plugin_that_replaces_a_held_name_is_not_said_to_register_nothing(tmp_path):
    """Two plugins replacing toy_l1 in turn: the second registered (it runs), yet the
    registry's size did not change and it was said to register nothing."""
    a = _write(tmp_path / "a.py", REPLACE_L1.replace("VALUE", "7.0"))
    b = _write(tmp_path / "b.py", REPLACE_L1.replace("VALUE", "9.0"))
    out = tmp_path / "r"
    args = ["run", "toy", "--plugin", str(a), "--plugin", str(b), "steps=1", "losses.toy_l1=1"]
    r = _drlab([*args, "--out", str(out)])
    assert r.returncode == 0 and "registered no loss" not in r.stderr, r.stderr
    rec = json.loads((out / "metrics.jsonl").read_text().splitlines()[0])
    assert abs(rec["loss/toy_l1"] - 9.0) < 1e-6
