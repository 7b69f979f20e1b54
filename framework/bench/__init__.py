"""Benchmarks run by `drlab bench NAME --json FILE`: module `framework.bench.NAME` exposes
`run(argv: list[str]) -> dict` and the CLI writes the dict as JSON."""
