# orchardgen: `make dataset` renders the default dataset, `make test` runs `make lint` (pyflakes), then the suite.
# Each sets up .venv first with what it needs (quick when pyproject.toml has not changed).

PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
DATA   ?= data/default
PYTEST_ARGS ?=

VENV42 := .venv-blender42
BPY42  ?= 4.2.23

.PHONY: setup setup-render setup-train dataset train study lint test test-fast test-blender42 bench trees clean \
	slurm-up slurm-down

# Each target installs what it needs: rendering (the core + bpy), training (+ torch, transformers), or all
# (+ the test tools). A stamp per extra set; reinstalled when pyproject.toml changes.
$(VENV)/.installed-%: pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip==24.3.1
	$(PY) -m pip install --quiet -e '.[$(subst +,$(comma),$*)]'
	@touch $@

comma := ,
setup-render: $(VENV)/.installed-render
setup-train: $(VENV)/.installed-render+train
setup: $(VENV)/.installed-render+train+test

DATASET_RECIPE ?= datasets/default.toml

# Render the default dataset (resumes if interrupted), validate it, summarise it, draw previews.
dataset: setup-render
	$(VENV)/bin/orchardgen dataset build $(DATASET_RECIPE) --out $(DATA)
	$(VENV)/bin/orchardgen dataset validate $(DATA)
	$(VENV)/bin/orchardgen dataset info $(DATA)
	$(VENV)/bin/orchardgen dataset preview $(DATA) --out $(DATA)/preview
	@echo "previews: $(DATA)/preview/index.html"

RUN ?= runs/default
WEIGHTS ?=
TRAIN_CONFIG ?= configs/train_default.toml

# Fine-tune DA2 on the `make dataset` output (tiny random init unless WEIGHTS=dir), predict the validation
# frames and print validation metrics per mask. Rerunning resumes (and stops at once when finished).
train: setup-train
	@test -f $(DATA)/dataset.json || $(MAKE) dataset DATA=$(DATA)
	$(VENV)/bin/orchardgen da2 train $(DATA) --config $(TRAIN_CONFIG) --out $(RUN) \
		$(if $(WEIGHTS),--weights $(WEIGHTS),--init tiny) $(if $(wildcard $(RUN)/latest),--resume,)
	$(VENV)/bin/orchardgen da2 predict $(DATA) --run $(RUN) --name $(notdir $(RUN)) --split val
	@for m in trunk tree spur; do $(VENV)/bin/orchardgen predictions eval $(DATA) --pred $(notdir $(RUN)) --mask $$m --no-plots \
		--out $(RUN)/eval_val_$$m.json || exit 1; done

OUT ?= runs/study
STUDY ?= studies/small.toml

# The study (orchardgen study run): predictions, calibration sweep, box anchors, fine-tuning per box-loss mode and
# composition, refiner grid, tables and OUT/report.html. Default: the small study on the bundled trees (tiny
# random models, 2 seeds); STUDY=studies/paper.toml WEIGHTS=dir for a real one. Rerunning skips verified steps.
study: setup-train
	$(VENV)/bin/orchardgen study run $(STUDY) --out $(OUT) $(if $(WEIGHTS),--weights $(WEIGHTS),)
	@echo "tables: $(OUT)/tables, report: $(OUT)/report.html"

# pyflakes (pinned in the test extra) over the package, the tests and the benches; no warnings allowed.
lint: setup
	$(PY) -m pyflakes orchardgen tests bench

# pytest-xdist: TEST_WORKERS processes (2: the CI machine's cores; 0 runs in this process), each file's tests on
# one worker, the SLURM tests on one (tests/conftest.py).
TEST_WORKERS ?= 2
test: setup lint
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadgroup $(PYTEST_ARGS)

# The fast loop: tests/unit (no Blender, no process started; tests/render and tests/e2e are left out).
test-fast: setup
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadgroup tests/unit $(PYTEST_ARGS)

# The tests that start Blender (marker `blender`: tests/render and the e2e tests that render) on Blender 4.2 LTS,
# in a venv of their own.
$(VENV42)/.installed: pyproject.toml
	@test -x $(VENV42)/bin/python || $(PYTHON) -m venv $(VENV42)
	$(VENV42)/bin/python -m pip install --quiet --upgrade pip==24.3.1
	$(VENV42)/bin/python -m pip install --quiet -e '.[test,pinned]' bpy==$(BPY42)
	@touch $@

test-blender42: $(VENV42)/.installed
	$(VENV42)/bin/python -m pytest -q -m blender $(PYTEST_ARGS)

# Every bench in bench/ (each prints its figures; bench/README.md has the ones measured here), one after another.
BENCHES := $(sort $(wildcard bench/*.py))
bench: setup
	@for b in $(BENCHES); do echo "== $$b"; $(PY) $$b || exit 1; done

# A one-node SLURM cluster in $(SLURM_DIR) for trying jobs by hand (needs slurm-wlm and munge; see docs/cluster.md):
# `make slurm-up`, then `export SLURM_CONF=$(SLURM_DIR)/slurm.conf`; `make slurm-down` stops its daemons.
SLURM_DIR ?= /tmp/orchardgen-slurm

slurm-up:
	python3 tools/slurm_local.py up $(SLURM_DIR)

slurm-down:
	python3 tools/slurm_local.py down $(SLURM_DIR)

# Regenerate the bundled demo trees from their recorded seeds.
trees: setup
	$(VENV)/bin/orchardgen trees generate --arch envy --count 4 --seed 7 --out trees
	$(VENV)/bin/orchardgen trees generate --arch ufo --count 2 --seed 7 --out trees
	$(VENV)/bin/orchardgen trees generate --arch tiny --count 1 --seed 0 --out trees

clean:
	rm -rf $(VENV) $(VENV42) .pytest_cache build *.egg-info
