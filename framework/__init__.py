"""drlab framework: backend, torch<->Mitsuba bridge, meshes, face model, cameras, ARAP,
optimisers, tracking, sweeps and the `drlab` CLI.

Import `framework.backend` (or anything that renders) before `drjit`/`mitsuba`: it selects the
Mitsuba variant and points Dr.Jit at a working libLLVM first.
"""
__version__ = "0.1.0"
