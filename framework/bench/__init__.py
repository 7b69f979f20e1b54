"""Benchmarks run by `drlab bench NAME --json FILE`: module `framework.bench.NAME` exposes
`run(argv: list[str]) -> dict` and the CLI writes the dict as JSON."""


def machine_info(variant=None, threads=None) -> dict:
    """Where bench numbers come from: cores, CPU model, Mitsuba variant, threads, GPU name (None
    without one), 1-minute load average at the call, the C allocator's policy
    (`framework.allocator`: it changes the speed of steps that allocate large tensors)."""
    import os
    import platform

    from drlab.framework.allocator import describe
    from drlab.framework.render import backend

    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next((ln.split(":", 1)[1].strip() for ln in fh if "model name" in ln), cpu)
    except OSError:
        pass
    return {
        "cores": os.cpu_count(),
        "cpu": cpu,
        "variant": variant,
        "threads": threads,
        "gpu": backend.cuda_gpu(),
        "loadavg_1min": os.getloadavg()[0],
        "allocator": describe(),
    }
