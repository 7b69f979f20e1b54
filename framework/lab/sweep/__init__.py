"""``drlab sweep SPEC.yaml --out DIR [--workers N] [--engine local|ray] [--address ADDR]``.

SPEC (YAML)::

    experiment: toy
    overrides: {steps: 40}             # applied to every trial (mapping or list of key=value)
    grid:                              # dotted key -> list of values (cartesian product)
      lr: [0.01, 0.03]
      losses.toy_l1: [0.0, 0.5]
    random:                            # optional: n samples per grid point
      n: 4
      seed: 0
      space: {hidden: {choice: [8, 16]}, noise: {uniform: [0.0, 0.1]},
              lr: {loguniform: [0.001, 0.1]}, steps: {randint: [10, 40]}}
    optuna:                            # optional instead of grid/random: a TPE search
      n_trials: 8
      seed: 0
      space: {lr: {loguniform: [0.001, 0.1]}}
    metric: {name: mse, mode: min}     # a (dotted) key of the trials' summary.json
    workers: 2                         # default for --workers

Each trial is its own run directory ``DIR/trials/ID`` (ID: a hash of its parameters) and its
output goes to ``DIR/logs/ID.log``. The index ``DIR/index.sqlite`` (WAL journal, busy
timeouts, one short transaction per update) has the table
``trials(id, idx, status, params, config, run_dir, metrics, metric, error, attempts, pid,
started, finished, updated)``; ``config``, ``params`` and ``metrics`` are JSON, ``run_dir``
is relative to DIR (``trials/ID``: a moved or copied DIR reads its own trials). Workers write
their own rows (running -> done/failed); the parent reconciles from the results. Re-running the
same command resumes: ``done`` trials are skipped, the others (killed, failed, pending) run
again and continue from their last checkpoint. A sweep stopped by SIGINT/SIGTERM marks the
trials it was running ``failed`` (``interrupted (SIGTERM)...``); a worker that dies (SIGKILL,
out of memory) fails only the trial it ran, the others go on in a new pool. ``drlab report``
shows a trial still ``running`` in the index that no process runs (a SIGKILLed sweep) as
``stopped``. Each row's config values and final metrics in one query::

    sqlite3 DIR/index.sqlite "SELECT id, status, json_extract(config, '$.lr'),
        json_extract(metrics, '$.mse'), error FROM trials ORDER BY idx"

A space entry is ``{choice: [...]}`` (or a bare list), ``{uniform: [low, high]}``,
``{loguniform: [low, high]}`` (0 < low) or ``{randint: [low, high]}``, low <= high; a key
may be in ``grid`` or in ``random.space``, not both; ``random.n`` >= 1. ``workers`` is capped
at the number of trials. ``DRLAB_TENSORBOARD=0`` (or ``--no-tensorboard``) turns TensorBoard
off for every trial.

Engines: ``local`` (default) is a process pool (spawned worker processes that die with the
sweep); ``ray`` submits Ray tasks to the cluster at ``--address`` (it must see DIR on a
shared filesystem and have drlab importable) or to a local Ray started on 127.0.0.1.
"""

from drlab.framework.lab.sweep.index import Index
from drlab.framework.lab.sweep.run import best_trial, cli_sweep, run_sweep
from drlab.framework.lab.sweep.spec import SweepError, expand, load_spec, trial_id

__all__ = [
    "Index",
    "SweepError",
    "best_trial",
    "cli_sweep",
    "expand",
    "load_spec",
    "run_sweep",
    "trial_id",
]
