"""The reference experiments, one package per method: ``drlab.runs.NAME`` holds the method's
``experiment`` module (registers experiment NAME), its default ``config.yaml`` and the models
and helpers that only that method uses. A new method is a copy of ``runs/toy/``."""
