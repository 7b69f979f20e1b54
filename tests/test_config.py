"""Configs: dataclass < YAML < overrides, dict fields, clear errors, CLI exit code 2."""

import enum
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Dict, List, Optional

import pytest

from drlab.framework.errors import ConfigError
from drlab.framework.lab.config import build_config, check_config_class, parse_override
from drlab.framework.lab.registry import list_experiments
from drlab.framework.testing import run_drlab

ROOT = Path(__file__).resolve().parent.parent


@dataclass
class Optim:
    lr: float = 0.1
    betas: tuple = (0.9, 0.99)


@dataclass
class Cfg:
    seed: int = 0
    quick: bool = False
    steps: int = 10
    name: str = "a"
    optim: Optim = field(default_factory=Optim)
    losses: Dict[str, float] = field(default_factory=lambda: {"mse": 1.0, "l1": 0.1})


def test_precedence_defaults_yaml_overrides(tmp_path):
    y = tmp_path / "c.yaml"
    y.write_text("steps: 20\noptim: {lr: 0.5}\nlosses: {vert: 80}\n")
    cfg = build_config(Cfg, [y], ["steps=30", "losses.my_loss=0.5", "optim.lr=2"])
    assert cfg.steps == 30 and cfg.optim.lr == 2.0 and cfg.name == "a"
    # a dict given in YAML replaces the default; a dotted override adds an entry
    assert dict(cfg.losses) == {"vert": 80.0, "my_loss": 0.5}


def test_unknown_key_lists_valid_keys(tmp_path):
    with pytest.raises(ConfigError) as e:
        build_config(Cfg, [], ["stepz=3"])
    msg = str(e.value)
    assert "'stepz'" in msg and "valid keys" in msg
    for k in ("seed", "quick", "steps", "optim.lr", "losses.<name>"):
        assert k in msg
    with pytest.raises(ConfigError, match="optim.lrr"):
        build_config(Cfg, [], ["optim.lrr=3"])
    y = tmp_path / "bad.yaml"
    y.write_text("optim: {nope: 1}\n")
    with pytest.raises(ConfigError, match=r"optim\.nope"):
        build_config(Cfg, [y])


def test_wrong_type():
    with pytest.raises(ConfigError, match="'steps' expects int"):
        build_config(Cfg, [], ["steps=abc"])
    with pytest.raises(ConfigError, match="quick"):
        build_config(Cfg, [], ["quick=maybe"])
    with pytest.raises(ConfigError, match="losses.x"):
        build_config(Cfg, [], ["losses.x=heavy"])
    with pytest.raises(ConfigError, match="key=value"):
        parse_override("steps")


def test_values_parse():
    assert parse_override("a.b=0.5") == ("a.b", 0.5)
    assert parse_override("x=true") == ("x", True)
    assert parse_override("x=[1,2]") == ("x", [1, 2])
    assert parse_override("x={a: 1}") == ("x", {"a": 1})
    # a flow mapping without the space YAML needs after the colon (as Hydra users write it)
    assert parse_override("losses={a:1,b:0.5}") == ("losses", {"a": 1, "b": 0.5})
    assert parse_override("x={a:{b:2}}") == ("x", {"a": {"b": 2}})
    assert parse_override("p=C:/data/x.png") == ("p", "C:/data/x.png")
    assert parse_override('m={"a:b": null}') == ("m", {"a:b": None})  # quoted: kept as written
    cfg = build_config(Cfg, [], ["quick=true", "name=hello world"])
    assert cfg.quick is True and cfg.name == "hello world"


def test_config_class_needs_seed_and_quick():
    @dataclass
    class NoSeed:
        quick: bool = False

    with pytest.raises(TypeError, match="seed"):
        check_config_class(NoSeed)


def test_every_registered_experiment_has_seed_and_quick():
    exps = list_experiments()
    assert "toy" in exps
    for name, spec in exps.items():
        check_config_class(spec.config)


_cli = partial(run_drlab, cwd=ROOT)


def test_cli_bad_input_exit_2_one_line_nothing_written(tmp_path, capsys):
    from drlab.framework.lab.runner import cli_run

    out = tmp_path / "run"
    for args in (
        ["stepz=1"],
        ["steps=abc"],
        ["--bogus"],
        ["losses.nope=1"],
        ["--config", "missing.yaml"],
        ["--steps"],
    ):
        assert cli_run(["toy", "--out", str(out), *args]) == 2, args
        lines = [l for l in capsys.readouterr().err.splitlines() if l.strip()]
        assert len(lines) == 1, lines
        assert not out.exists()
    # through the real `drlab` entry (framework.cli)
    r = _cli(["run", "nosuchexp", "--out", str(out)])
    assert r.returncode == 2 and "toy" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = _cli(["run", "toy", "--out", str(out), "steps=abc"])
    assert r.returncode == 2 and "'steps' expects int" in r.stderr
    assert not out.exists()


@pytest.mark.parametrize(
    "args, needle",
    [
        (["toy", "seed=-1"], "seed=-1: a seed must be an integer in 0..4294967295"),
        (["wrinkles", "seed=4294967296"], "seed=4294967296"),
        (["lego", "heldout_seed=-3"], "heldout_seed=-3"),
        # learning rates past float32: Adam failed at its first step (neo3df, wrinkles: "cannot
        # be converted to type float without overflow") or wrote inf into the vertices (lego)
        (["neo3df", "lr=1e300"], "lr=1e+300: a learning rate must be a finite number"),
        (["wrinkles", "lr=1e39"], "lr=1e+39: a learning rate must be"),
        (["lego", "code_lr_scale=1e300"], "code_lr_scale=1e+300: a learning rate"),
        (["toy", "lr=1e39"], "lr=1e+39: a learning rate must be a finite number in [0"),
        (["toy", "lr=3e38"], "lr=3e+38: a learning rate must be a finite number in [0, 1e+30]"),
        (["toy", "steps=9999999999999999999999"], "steps=9999999999999999999999: an integer"),
        (["neo3df", "joint_losses={soft_iou:-1}"], "joint_losses.soft_iou=-1.0: a loss weight"),
        (["lego", "scene=face_segments"], "lego needs a HierarchicalFaceScene"),
        (["lego", "scene=skin_patch"], "Usable here: hierarchical_face"),
        (["neo3df", "scene=hierarchical_face"], "neo3df needs a FaceSegments"),
        (["wrinkles", "scene=light_rig"], "wrinkles needs a SkinPatch"),
        (["lego", "omega0=0"], "omega0=0.0: must be > 0"),
        (["lego", "pyramid_levels=7"], "pyramid_levels=7: the smallest view is 32 px (quick=true)"),
        (
            [
                "lego",
                "losses={lego_vert: 0, lego_geo: 0, lego_in: 0, lego_across: 0, lego_style: 0}",
            ],
            "at least one weight must be > 0",
        ),
    ],
)
def test_values_a_run_would_fail_on_are_refused_before_its_directory(
    tmp_path, capsys, args, needle
):
    """Found by a probe of the CLI: each of these passed the config checks and failed only after
    the run directory was written (a traceback, exit 1, a `failed` run left behind)."""
    from drlab.framework.lab.runner import cli_run

    out = tmp_path / "run"
    assert cli_run([args[0], "--out", str(out), "quick=true", *args[1:]]) == 2
    lines = [l for l in capsys.readouterr().err.splitlines() if l.strip()]
    assert len(lines) == 1 and needle in lines[0], lines
    assert not out.exists()


def test_flags_map_to_keys(tmp_path):
    from drlab.framework.lab.registry import get_experiment
    from drlab.framework.lab.runner import experiment_overrides

    spec = get_experiment("toy")
    assert experiment_overrides(
        spec, ["--quick", "--steps", "5", "--lr=0.5", "--seed", "3", "a=1"]
    ) == ["quick=true", "steps=5", "lr=0.5", "seed=3", "a=1"]
    assert experiment_overrides(spec, ["--no-quick"]) == ["quick=false"]


class Mode(enum.Enum):
    fast = 1
    slow = 2


@dataclass
class Typed:
    seed: int = 0
    quick: bool = False
    mode: Mode = Mode.fast
    maybe: Optional[float] = None
    sizes: List[int] = field(default_factory=lambda: [1, 2])
    optim: Optim = field(default_factory=Optim)
    odd: int = 1

    def __post_init__(self):
        if self.odd % 2 == 0:
            raise ValueError(f"odd={self.odd}\nmust be odd")


def test_enum_keys_resolve_to_names_and_round_trip():
    """config.yaml, run.json and sweep ids are plain YAML/JSON: an enum key is its name there
    (an Enum object made every run with an enum key fail writing config.yaml)."""
    from types import SimpleNamespace

    from drlab.framework.lab.config import load_experiment_config, to_yaml

    spec = SimpleNamespace(config=Typed, yaml_path=None, module=__name__)
    cfg, d = load_experiment_config(spec, ["mode=slow"])
    assert cfg.mode is Mode.slow and d["mode"] == "slow"
    assert "mode: slow" in to_yaml(d)
    again, _ = load_experiment_config(spec, base=d)  # a resume builds from the saved dict
    assert again.mode is Mode.slow


def test_wrong_type_and_section_errors_list_valid_keys():
    for bad in ("maybe=str", "sizes=[a]", "optim=3", "mode=medium"):
        with pytest.raises(ConfigError) as e:
            build_config(Typed, [], [bad])
        msg = str(e.value)
        assert bad.split("=")[0] in msg and "valid keys: seed, quick, mode, maybe" in msg, msg


def test_post_init_value_error_is_one_line_config_error():
    with pytest.raises(ConfigError) as e:
        build_config(Typed, [], ["odd=2"])
    assert str(e.value) == "config for Typed: ValueError: odd=2 must be odd"


def test_help_shows_annotations_and_enum_names():
    from drlab.framework.lab.config import describe_config

    text = describe_config(Typed)
    assert "(Optional[float])" in text and "(List[int])" in text
    assert "mode        = 'fast'   " in text


def test_numbers_read_as_yaml_1_2_and_duplicate_keys_are_refused(tmp_path):
    """PyYAML reads YAML 1.1: ``steps=010`` ran 8 steps (octal) and ``steps=1:05`` 65
    (base 60), in overrides, --config files and sweep grids alike. Now 010 is 10, 1:05 is the
    text "1:05" (a type error for an int key), 0o10 / 0x10 are 8 / 16. A key given twice in a
    file (the first silently lost) is a one-line error naming it and its lines."""
    assert parse_override("steps=010") == ("steps", 10)
    assert parse_override("steps=0o10") == ("steps", 8)
    assert parse_override("steps=0x10") == ("steps", 16)
    assert parse_override("name=1:05") == ("name", "1:05")
    assert parse_override("optim.lr=1e-3") == ("optim.lr", 0.001)
    with pytest.raises(ConfigError, match="steps"):
        build_config(Cfg, overrides=["steps=1:05"])
    f = tmp_path / "c.yaml"
    f.write_text("steps: 010\noptim:\n  lr: 2.5e-1\n")
    cfg = build_config(Cfg, [f])
    assert cfg.steps == 10 and cfg.optim.lr == 0.25
    f.write_text("steps: 5\nname: b\nsteps: 7\n")
    with pytest.raises(ConfigError, match=r"c.yaml: invalid YAML \(key 'steps' given twice "
                       r"\(lines 1 and 3"):  # fmt: skip
        build_config(Cfg, [f])
    from drlab.framework.lab.sweep.spec import SweepError, load_spec

    spec = tmp_path / "s.yaml"
    spec.write_text("experiment: toy\ngrid:\n  lr: [0.01]\ngrid:\n  hidden: [4]\n")
    with pytest.raises(SweepError, match="key 'grid' given twice"):
        load_spec(spec)


def test_an_override_with_nothing_after_the_equals_sign_says_so():
    """`target_camera=` read as null and was reported as "expects str, got None"."""
    from drlab.framework.lab.config import load_experiment_config
    from drlab.framework.lab.registry import get_experiment

    with pytest.raises(ConfigError, match="'target_camera' has no value"):
        load_experiment_config(get_experiment("neo3df"), ["target_camera="])


@pytest.mark.parametrize("value", ["yes", "on", "1", "no"])
def test_a_bool_key_is_true_or_false(value, tmp_path, capsys):
    """YAML 1.2's booleans are true and false: OmegaConf's parser had read `quick=yes` (and
    `on`, `1`) as true, and a config file's `quick: yes` too."""
    from drlab.framework.testing import drlab_main

    rc = drlab_main(["run", "toy", f"quick={value}", "--out", tmp_path / "r"])
    err = capsys.readouterr().err
    assert rc == 2 and "is true or false (YAML 1.2)" in err, err
    assert not (tmp_path / "r").exists()
    from drlab.framework.lab.config import strict_yaml_load

    assert strict_yaml_load(f"quick: {value}\nflag: true") == {
        "quick": value if value != "1" else 1,
        "flag": True,
    }


def test_an_experiments_layers_in_order_dataclass_yaml_config_files_overrides(tmp_path):
    """`load_experiment_config` layers the dataclass defaults, the experiment's config.yaml,
    each --config file in the order given, then key=value overrides: each later layer wins for
    the keys it sets and leaves the others (the toy experiment: its config.yaml sets steps 60,
    lr 0.02)."""
    from drlab.framework.lab.config import load_experiment_config
    from drlab.framework.lab.registry import get_experiment

    spec = get_experiment("toy")
    _, d = load_experiment_config(spec)
    assert d["steps"] == 60 and d["lr"] == 0.02
    a, b = tmp_path / "a.yaml", tmp_path / "b.yaml"
    a.write_text("steps: 7\nlr: 0.5\n")
    b.write_text("lr: 0.25\n")
    _, d = load_experiment_config(spec, extra_yaml=[a])
    assert (d["steps"], d["lr"]) == (7, 0.5)
    _, d = load_experiment_config(spec, extra_yaml=[a, b])
    assert (d["steps"], d["lr"]) == (7, 0.25)
    _, d = load_experiment_config(spec, extra_yaml=[b, a])
    assert (d["steps"], d["lr"]) == (7, 0.5)
    _, d = load_experiment_config(spec, ["lr=0.125"], extra_yaml=[a, b])
    assert (d["steps"], d["lr"]) == (7, 0.125)
    assert d["checkpoint_every"] == 10  # config.yaml's, set by no later layer
