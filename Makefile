# bev2pr: `make test` installs into .venv and runs the checks.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
# Stamps: the package and its requirements (enough for make demo), then its [dev] extra (make test).
STAMP := $(VENV)/.bev2pr-installed
DEV_STAMP := $(VENV)/.bev2pr-dev-installed
export HF_HUB_OFFLINE := 1
export MPLBACKEND := Agg

.PHONY: install test test-floors lint bench clean demo

$(PY):
	$(PYTHON) -m venv $(VENV)

# Re-install only when the requirements change (editable install: code changes need nothing). make demo
# installs without the [dev] extra: 3.1 minutes on 2 cores instead of 4.2.
$(STAMP): pyproject.toml constraints.txt | $(PY)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e . -c constraints.txt
	touch $(STAMP)

$(DEV_STAMP): $(STAMP)
	$(PY) -m pip install -q -e '.[dev]' -c constraints.txt
	touch $(DEV_STAMP)

install: $(DEV_STAMP)

lint: install
	$(VENV)/bin/ruff check src tests benchmarks

test: lint
	$(VENV)/bin/pytest -q

# The lower bounds of the requirements (constraints-floors.txt) on the tests that exercise those libraries:
# Lightning and jsonargparse (the CLIs), timm (the trunk), torchmetrics (recall), faiss (the place database, recall
# by radius), utm (bev2pr eval's lat/lon).
FLOORS_VENV := .venv-floors
FLOOR_TESTS := tests/app/test_lightning_cli.py tests/aggregators tests/eval tests/place/test_place.py \
	tests/vpr/test_vpr.py::test_cli_fit_step tests/bev/test_bev_model.py::test_cli_fit_validate_predict \
	tests/app/test_eval.py::test_recall_by_radius_is_the_brute_force \
	tests/app/test_eval.py::test_latitude_longitude_go_to_one_utm_zone_as_pyproj_puts_them
# The floors venv sees .venv's packages after its own (a .pth line), so pip installs there only what the floors
# change: torch and torchvision (5.5 GB) are not installed twice, on a CI disk that may be short.
SITE := import sysconfig; print(sysconfig.get_path('purelib'))
$(FLOORS_VENV)/.installed: pyproject.toml constraints.txt constraints-floors.txt $(DEV_STAMP)
	$(PYTHON) -m venv $(FLOORS_VENV)
	$(PY) -c "$(SITE)" > "$$($(FLOORS_VENV)/bin/python -c "$(SITE)")/bev2pr-main-venv.pth"
	$(FLOORS_VENV)/bin/python -m pip install -q -e '.[dev]' -c constraints.txt -c constraints-floors.txt
	touch $@

test-floors: $(FLOORS_VENV)/.installed
	$(FLOORS_VENV)/bin/python -m pytest -q -p no:cacheprovider $(FLOOR_TESTS)

# --- make demo: the synthetic town end to end, with the same `bev2pr` commands and configs a user runs ---------
# Town and index go to data/ (the configs' paths), runs to runs/demo/. Every step leaves a stamp when it
# finishes, so a second `make demo` redoes nothing; an interrupted training resumes from its last.ckpt.
# The town is the default world rendered at 400×225 instead of 800×450: the demo's 256×96 input needs no
# more, and it renders in 1.9 minutes instead of 3.3. `make demo DEMO_TOWN_SIZE=800x450` renders the full size.
DEMO ?= runs/demo
BEV2PR := $(VENV)/bin/bev2pr
# The demo's recipe (configs/synthetic/demo_stage*.yaml): the configs' method, fewer epochs, smaller images.
# `make demo DEMO_STAGE1= DEMO_STAGE2=` trains the configs' full budget instead.
DEMO_STAGE1 ?= --config configs/synthetic/demo_stage1.yaml
DEMO_STAGE2 ?= --config configs/synthetic/demo_stage2.yaml
DEMO_TOWN_SIZE ?= 400x225
DEMO_RUN := --trainer.logger.init_args.save_dir=$(DEMO) --trainer.logger.init_args.version=0
STAGE1 := $(DEMO)/bev_synthetic/version_0/checkpoints/last.ckpt
DONE := $(DEMO)/.done

data/synth/.bev2pr-output.json: | $(STAMP)
	@echo "== 1/5 the synthetic town (bev2pr synth)"
	@mkdir -p $(DEMO)
	$(BEV2PR) synth --out data/synth --image-size $(DEMO_TOWN_SIZE) --preview $(DEMO)/town.png --overwrite

data/synth-index/.bev2pr-output.json: data/synth/.bev2pr-output.json
	@echo "== 2/5 its VPR-NuScenes index (bev2pr index)"
	$(BEV2PR) index --dataroot data/synth --out data/synth-index --overwrite

$(DONE)/stage1: data/synth-index/.bev2pr-output.json
	@echo "== 3/5 Stage I, camera to BEV, then its BEV maps of the test split"
	$(BEV2PR) bev fit --config configs/synthetic/bev_pretrain.yaml $(DEMO_STAGE1) $(DEMO_RUN) \
		$$(test -f $(STAGE1) && echo --ckpt_path=$(STAGE1))
	$(BEV2PR) bev predict --config configs/synthetic/bev_pretrain.yaml $(DEMO_STAGE1) $(DEMO_RUN) --ckpt_path=$(STAGE1)
	@mkdir -p $(DONE) && touch $@

# $(call stage2,config name): fit, then the test split's descriptors from the best checkpoint (vpr predict). The
# report computes their recall@k, the numbers `vpr test` prints, so the demo does not run it (0.7 minutes a row).
define stage2
$(DONE)/$(1): $(DONE)/stage1
	@echo "== 4/5 Stage II, $(1)"
	$(BEV2PR) vpr fit --config configs/synthetic/$(1).yaml $(DEMO_STAGE2) $(DEMO_RUN) \
		--model.stage1_checkpoint=$(STAGE1) --checkpoint.filename=best \
		$$$$(test -f $(DEMO)/$(1)/version_0/checkpoints/last.ckpt && \
		     echo --ckpt_path=$(DEMO)/$(1)/version_0/checkpoints/last.ckpt)
	$(BEV2PR) vpr predict --config configs/synthetic/$(1).yaml $(DEMO_STAGE2) $(DEMO_RUN) --model.stage1_checkpoint=$(STAGE1) \
		--ckpt_path=$(DEMO)/$(1)/version_0/checkpoints/best.ckpt --data.predict_split=test
	@touch $$@
endef
$(eval $(call stage2,vpr_convap))
$(eval $(call stage2,vpr_convap_bev))

$(DEMO)/report/results.md: $(DONE)/vpr_convap $(DONE)/vpr_convap_bev
	@echo "== 5/5 the report: results table, recall curves, retrieval examples, BEV maps (bev2pr report)"
	$(BEV2PR) report $(DEMO)/vpr_convap/version_0 $(DEMO)/vpr_convap_bev/version_0 \
		--stage1 $(DEMO)/bev_synthetic/version_0 --out $(DEMO)/report --overwrite

demo: $(DEMO)/report/results.md
	@echo "Synthetic town, test split, one seed. Both rows share one frozen Stage I bottom: w/o BEV is the paper's"
	@echo "Table 4 row 2 (no structural stream), w/ BEV is row 4 (BEV2PR); the delta is the structural stream's own."
	@cat $(DEMO)/report/results.md
	@echo "everything is in $(DEMO)/ (tensorboard --logdir $(DEMO))"

bench: install
	$(PY) benchmarks/aggregators.py

clean:
	rm -rf $(VENV) $(FLOORS_VENV) build dist src/*.egg-info .pytest_cache .ruff_cache
