"""Sweep specs: loading and checking ``SPEC.yaml``, expanding grids and random samples into
trials, and the trials' ids."""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import random as _random
from pathlib import Path
from typing import Any, Dict, List

from drlab.framework.errors import DrlabInputError
from drlab.framework.lab import config as cfgmod

SPEC_KEYS = ("experiment", "overrides", "grid", "random", "optuna", "metric", "workers", "name")


class SweepError(DrlabInputError):
    """A bad sweep spec or sweep directory."""


def overrides_list(ov: Any) -> List[tuple]:
    if ov is None:
        return []
    if isinstance(ov, dict):
        return [(str(k), v) for k, v in ov.items()]
    if isinstance(ov, list):
        out = []
        for item in ov:
            if not isinstance(item, str):
                raise SweepError(f"overrides: list items must be key=value strings, got {item!r}")
            out.append(cfgmod.parse_override(item))
        return out
    raise SweepError(f"overrides must be a mapping or a list of key=value, got {type(ov).__name__}")


#: the distributions of a random or optuna search space, with their arguments
DISTRIBUTIONS = {
    "choice": "a list of values",
    "uniform": "[low, high], low <= high",
    "loguniform": "[low, high], 0 < low <= high",
    "randint": "[low, high], integers, low <= high",
}


def _distribution(dist: Any, where: str) -> tuple:
    """(kind, args) of one space entry (a bare list is a choice); a `SweepError` naming the
    key when it is not one known distribution with its arguments. Checked apart from the
    arguments, so an unknown name is reported as such, with the known ones."""
    if isinstance(dist, list):
        dist = {"choice": dist}
    known = ", ".join(DISTRIBUTIONS)
    if not isinstance(dist, dict) or len(dist) != 1:
        raise SweepError(f"{where}: expected one of {known} with its arguments, got {dist!r}")
    ((kind, args),) = dist.items()
    if kind not in DISTRIBUTIONS:
        raise SweepError(f"{where}: unknown distribution {kind!r} (known: {known})")
    return kind, args


def _bad_args(where: str, kind: str, args: Any) -> SweepError:
    return SweepError(
        f"{where}: bad arguments {args!r} for {kind} (expected {DISTRIBUTIONS[kind]})"
    )


def check_space(space: Any, where: str) -> None:
    """A `SweepError` naming the key for a space entry that is not a known distribution with
    usable arguments (``[low, high]`` with ``low <= high``; loguniform: both > 0; randint:
    integers; choice: a non-empty list), checked whether or not anything is sampled."""
    if not isinstance(space, dict) or not space:
        raise SweepError(f"{where}: expected a non-empty mapping {{key: {{dist: args}}}}")
    for key, dist in space.items():
        kind, args = _distribution(dist, f"{where}.{key}")
        if kind == "choice":
            if not isinstance(args, list) or not args:
                raise _bad_args(f"{where}.{key}", kind, args)
            continue
        ok = isinstance(args, list) and len(args) == 2
        ok = ok and all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in args)
        ok = ok and all(math.isfinite(a) for a in args) and args[0] <= args[1]
        if kind == "loguniform":
            ok = ok and args[0] > 0
        if kind == "randint":
            ok = ok and all(isinstance(a, int) for a in args)
        if not ok:
            raise _bad_args(f"{where}.{key}", kind, args)


def sample_space(space: Dict[str, Any], rng: _random.Random, where: str) -> Dict[str, Any]:
    out = {}
    for key, dist in space.items():
        kind, args = _distribution(dist, f"{where}.{key}")
        try:
            if kind == "choice":
                out[key] = rng.choice(list(args))
            elif kind == "uniform":
                out[key] = rng.uniform(float(args[0]), float(args[1]))
            elif kind == "loguniform":
                out[key] = math.exp(rng.uniform(math.log(float(args[0])), math.log(float(args[1]))))
            else:  # randint
                out[key] = rng.randint(int(args[0]), int(args[1]))
        except (TypeError, ValueError, IndexError, KeyError):
            raise _bad_args(f"{where}.{key}", kind, args) from None
    return out


def optuna_distribution(key: str, dist: Any):
    import optuna.distributions as od

    where = f"optuna.space.{key}"
    kind, a = _distribution(dist, where)
    try:
        if kind == "choice":
            return od.CategoricalDistribution(list(a))
        if kind == "uniform":
            return od.FloatDistribution(float(a[0]), float(a[1]))
        if kind == "loguniform":
            return od.FloatDistribution(float(a[0]), float(a[1]), log=True)
        return od.IntDistribution(int(a[0]), int(a[1]))
    except (TypeError, ValueError, IndexError, KeyError):  # (optuna: ValueError for low > high)
        raise _bad_args(where, kind, a) from None


def trial_id(params: Dict[str, Any], tag: str = "") -> str:
    blob = json.dumps(params, sort_keys=True, default=str) + tag
    return hashlib.sha1(blob.encode()).hexdigest()[:10]


def load_spec(path: Path) -> Dict[str, Any]:
    from drlab.framework.lab.config import load_yaml

    spec = load_yaml(path, "sweep spec", SweepError)
    unknown = sorted(set(spec) - set(SPEC_KEYS))
    if unknown:
        raise SweepError(
            f"sweep spec {path}: unknown key(s) {unknown}; valid keys: {', '.join(SPEC_KEYS)}"
        )
    if not spec.get("experiment"):
        raise SweepError(f"sweep spec {path}: missing 'experiment'")
    if not isinstance(spec["experiment"], str):
        raise SweepError(
            f"sweep spec {path}: experiment must be a name, got {spec['experiment']!r}"
        )
    w = spec.get("workers")
    if w is not None and (isinstance(w, bool) or not isinstance(w, int) or w < 1):
        raise SweepError(f"sweep spec {path}: workers must be a positive integer, got {w!r}")
    for k in ("random", "optuna"):
        v = spec.get(k)
        if v is not None and not isinstance(v, dict):
            raise SweepError(f"sweep spec {path}: {k} must be a mapping, got {type(v).__name__}")
        for n in ("n", "n_trials", "seed"):
            x = (v or {}).get(n)
            low = 0 if n == "seed" else 1  # a sweep of no trials is a mistake, not a no-op
            if x is not None and (isinstance(x, bool) or not isinstance(x, int) or x < low):
                raise SweepError(
                    f"sweep spec {path}: {k}.{n} must be an integer >= {low}, got {x!r}"
                )
        if v is not None:
            check_space(v.get("space"), f"sweep spec {path}: {k}.space")
    metric = spec.get("metric")
    if metric is not None:
        if isinstance(metric, str):
            metric = {"name": metric, "mode": "min"}
        if (
            not isinstance(metric, dict)
            or "name" not in metric
            or metric.setdefault("mode", "min") not in ("min", "max")
        ):
            raise SweepError(f"sweep spec {path}: metric must be {{name: KEY, mode: min|max}}")
        spec["metric"] = metric
    for k in ("grid",):
        g = spec.get(k)
        if g is not None and (
            not isinstance(g, dict) or not all(isinstance(v, list) and v for v in g.values())
        ):
            raise SweepError(f"sweep spec {path}: grid must map dotted keys to non-empty lists")
    _check_no_double_keys(spec, path)
    if spec.get("optuna") is not None and not spec.get("metric"):
        raise SweepError(f"sweep spec {path}: optuna needs a metric")
    return spec


def _check_no_double_keys(spec: Dict[str, Any], path: Path) -> None:
    """A key swept by both ``grid`` and ``random.space`` (the random value would silently
    replace every grid value, so the grid's points would be lost) is a `SweepError`."""
    grid = spec.get("grid") or {}
    space = (spec.get("random") or {}).get("space") or {}
    both = sorted(set(grid) & set(space))
    if both:
        raise SweepError(
            f"sweep spec {path}: key(s) {', '.join(both)} in both grid and random.space "
            "(the random value would replace every grid value); sweep each key in one of them"
        )


def expand(spec: Dict[str, Any]) -> List[Dict[str, Any]]:
    """The trials' parameter dicts (grid x random samples), in a deterministic order."""
    grid = spec.get("grid") or {}
    keys = list(grid)
    points = [dict(zip(keys, vals)) for vals in itertools.product(*(grid[k] for k in keys))] or [{}]
    rnd = spec.get("random")
    if rnd:
        if not isinstance(rnd, dict) or not isinstance(rnd.get("space"), dict):
            raise SweepError("random: expected {n: N, seed: S, space: {key: {dist: args}}}")
        rng = _random.Random(int(rnd.get("seed", 0)))
        n = int(rnd.get("n", 1))
        points = [
            {**p, **sample_space(rnd["space"], rng, "random.space")}
            for p in points
            for _ in range(n)
        ]
    return points


#: spec keys that do not change which trials a sweep holds (ignored when a spec is compared)
SPEC_COSMETIC = ("workers", "name")


def spec_changes(old: Dict[str, Any], new: Dict[str, Any]) -> List[str]:
    """The dotted keys whose values differ between two specs (cosmetic keys ignored), sorted.

    Both are compared as JSON (so 1 and 1.0, tuples and lists, are the same value), and their
    overrides as {key: value} (a mapping and a list of key=value saying the same are equal)."""

    def norm(s):
        d = {k: v for k, v in (s or {}).items() if k not in SPEC_COSMETIC}
        if d.get("overrides") is not None:
            try:
                d["overrides"] = dict(overrides_list(d["overrides"]))
            except DrlabInputError:  # a bad list: compared as written
                pass
        return json.loads(json.dumps(d, default=str))

    a, b = cfgmod.flatten_dotted(norm(old)), cfgmod.flatten_dotted(norm(new))
    return sorted(k for k in set(a) | set(b) if a.get(k, "<unset>") != b.get(k, "<unset>"))
