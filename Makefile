# Two commands for a fresh clone:  make demo  (the main job: a tuning run)  and  make test.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-slow test-all bench clean

$(STAMP): pyproject.toml deploy/pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e ./deploy -e ".[test]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/jaxslide tune --config configs/tune.toml --out results/tune

# Two pytest-xdist workers: most of the suite's time is XLA compiles, each single-threaded, so
# two processes keep both cores of the CI machine busy. --dist loadgroup hands out single
# tests, except that the files with module-scoped fixtures (the 2-device subprocess of
# test_sharding, a tuning run) mark themselves as one xdist_group, which stays on one worker,
# so each fixture is built once; a whole-file split (loadfile) left one worker on the
# benchmark smoke tests' file long after the other was done.
# make test skips the tests marked slow (over ~20 s each on the 2-core CPU: end-to-end runs,
# gradient checks through long rollouts, the 2-device subprocess); make test-slow runs only
# those, make test-all both. CI (.ci/run) runs make test, then make test-slow.
PYTEST := $(BIN)/python -m pytest -q -n 2 --dist loadgroup --durations=25

test: $(STAMP)
	$(PYTEST) -m "not slow"

test-slow: $(STAMP)
	$(PYTEST) -m slow

test-all: $(STAMP)
	$(PYTEST)

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_sim.py --json results/bench_sim.json
	$(BIN)/python benchmarks/bench_estimator.py --json results/bench_estimator.json
	$(BIN)/python benchmarks/bench_tune.py --json results/bench_tune.json

clean:
	rm -rf $(VENV) results
