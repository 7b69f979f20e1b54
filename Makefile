# drlab: `make demo` runs the main job, `make test` the test suite; both set up first.
PY := .venv/bin/python
export OMP_NUM_THREADS ?= 2
# test files run on this many pytest-xdist workers, each file whole on one worker (its module
# fixtures built once): much of the suite is drlab processes starting up, on one core each
TEST_JOBS ?= 2

.PHONY: setup test lint demo bench clean
setup:
	@bash scripts/setup.sh

test: setup lint
	$(PY) -m pytest -q -n $(TEST_JOBS) --dist loadfile tests

lint: setup
	.venv/bin/ruff check .
	.venv/bin/ruff format --check .

demo: setup
	.venv/bin/drlab demo

bench: setup
	mkdir -p runs/out/bench
	.venv/bin/drlab bench render --json runs/out/bench/render.json
	.venv/bin/drlab bench arap --json runs/out/bench/arap.json
	.venv/bin/drlab bench lego --json runs/out/bench/lego.json
	.venv/bin/drlab bench wrinkles --json runs/out/bench/wrinkles.json

clean:
	rm -rf runs/out .pytest_cache
