# `make demo`: set up, generate synthetic rooms, train the CPU recipe, reconstruct and score held-out rooms.
# `make test`: set up and run the whole test suite (what CI runs).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.atlas-installed
OUT ?= outputs/demo

.PHONY: setup demo test test-fast bench clean-demo

setup: $(STAMP)

$(STAMP): pyproject.toml
	@bash scripts/system_deps.sh
	@bash scripts/check_disk.sh $(VENV)
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.14.1 torchvision==0.29.1
	$(PY) -m pip install -q -e ".[test]"
	$(PY) -m pip install -q -e examples/atlas_normals
	@touch $(STAMP)

demo: $(STAMP)
	$(PY) -m atlas.training.demo out=$(OUT)

test: $(STAMP)
	$(PY) -m pytest -q -p no:cacheprovider tests

test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow" tests

# every benchmark, one summary in benchmarks/results/summary.{json,md} (about 20 min on 2 quiet cores: 5.5 min before train_speed and train_step_parts, which take about 9, then ray_march and decoder_compile, about 5)
bench: $(STAMP)
	$(PY) benchmarks/run_all.py

clean-demo:
	rm -rf $(OUT)
