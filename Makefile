# `make repro` and `make test` work on a fresh clone: they create .venv and install the project.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export PATH := $(abspath $(BIN)):$(PATH)
export DVC_NO_ANALYTICS := 1

.PHONY: install repro test lint bench bench-repro bench-scale check-plots clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet -e '.[test]'
	$(BIN)/python -c "import dmlram, torch, torchvision, timm, dvc, pybullet, tensorflow_datasets, ray.data"
	touch $(STAMP)

install: $(STAMP)

# one private local Ray head for the whole run (each stage connects in ~1 s instead of starting
# Ray); with RAY_ADDRESS already set, the stages use that cluster instead
repro: $(STAMP)
	$(BIN)/python -m dmlram.cluster $(BIN)/dvc repro

lint: $(STAMP)
	$(BIN)/ruff check .

test: lint
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/python bench/featurize.py

# cold `dvc repro` of the default pipeline in a scratch clone, with each stage's fixed cost
bench-repro: $(STAMP)
	$(BIN)/python bench/repro.py

# time and peak memory (PSS of each stage's process tree) of `dvc repro` at N and 4N episodes
bench-scale: $(STAMP)
	$(BIN)/python bench/scale.py

# render `dvc plots show` in headless Chromium (apt-get install chromium) and check every figure
# and training curve is drawn; needs the pipeline's outputs (`make repro`) and npm for vega
check-plots: $(STAMP)
	$(BIN)/python tools/check_plots_page.py

clean:
	rm -rf data models dvclive
