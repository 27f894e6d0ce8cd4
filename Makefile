# Entry points. Each target sets the machine up first (idempotent, seconds when already done).
PY := .venv/bin/python
export HF_HUB_OFFLINE := 1

.PHONY: setup test test-all test-ray demo bench

setup:
	bash scripts/setup.sh

test: setup
	$(PY) -m pytest -m "not slow and not gpu" -q

test-all: setup
	$(PY) -m pytest -q

# Ray is an optional extra: this installs it, then runs the tests that need it (skipped elsewhere).
test-ray: setup
	$(PY) -m pip install -q -e '.[ray]'
	$(PY) -m pytest -q tests/test_ray.py

demo: setup
	$(PY) scripts/demo.py --out reports/demo

bench: setup
	$(PY) scripts/bench/bench_env.py
