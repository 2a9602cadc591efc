# bev2pr: `make test` installs into .venv and runs the checks.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
# Stamps: the package and its requirements (enough for make demo), then its [dev] extra (make test).
STAMP := $(VENV)/.bev2pr-installed
DEV_STAMP := $(VENV)/.bev2pr-dev-installed
export HF_HUB_OFFLINE := 1
export MPLBACKEND := Agg

.PHONY: install test test-floors lint bench clean demo reproduce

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

# Two pytest-xdist workers (one thread each), a test file to a worker: its module fixtures are built once. The
# 15 slowest tests are listed at the end.
TEST_WORKERS ?= 2
test: lint
	$(VENV)/bin/pytest -q -n $(TEST_WORKERS) --dist loadfile --durations=15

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

# --- make demo: the synthetic town end to end, with the configs' own recipe and the `bev2pr` commands a user runs --
# Town and index go to data/ (the configs' paths), runs to runs/demo/. The recipe: the default 800×450 town, its
# index, Stage I from configs/synthetic/bev_pretrain.yaml (8 epochs) with seed DEMO_STAGE1_SEED, its BEV maps of the
# test split, then Conv-AP without BEV (configs/synthetic/vpr_convap.yaml, the paper's Table 4 ②) and with BEV
# (vpr_convap_bev.yaml, ④) for each Stage II seed of DEMO_SEEDS, their test descriptors, and the report: each
# seed's row, mean ± std, Δ per seed, the training-free references and the verdict against CLAIM. The demo is the
# first Stage I of make reproduce's 3 × 3 (same seeds, same folders' layout). Every step leaves a stamp when it
# finishes, so a second `make demo` redoes nothing; an interrupted training resumes from its last.ckpt.
DEMO ?= runs/demo
DEMO_STAGE1_SEED ?= 31
DEMO_SEEDS ?= 41 42 43
# The README's claim, the Δ (w/ − w/o BEV) as SUBSET@K=MEAN:STD over make reproduce's 3 × 3 held-out runs
# (docs/results.md, 2026-12-22). On another CPU float rounding makes each Stage I another draw, so a run is checked
# against the spread of such draws, not against one machine's digits. The report says whether the measured mean
# lies within the claim's std.
CLAIM ?= hard@1=-0.9:2.0 whole@1=1.2:1.3
BEV2PR := $(VENV)/bin/bev2pr
SYNTH := configs/synthetic
STAGE2_CONFIGS := vpr_convap vpr_convap_bev
# The recipe's files: a run folder trained by other ones is never resumed or reported as this recipe's.
RECIPE_FILES := $(SYNTH)/bev_pretrain.yaml $(addprefix $(SYNTH)/,$(addsuffix .yaml,$(STAGE2_CONFIGS)))
MADE := runs/.make
# $(call timed,FOLDER,STEP,COMMAND): COMMAND, then "STEP<tab>start<tab>end" (epoch seconds) in FOLDER/minutes.tsv.
timed = t0=$$(date +%s) && $(3) && printf '%s\t%s\t%s\n' "$(2)" "$$t0" "$$(date +%s)" >> $(1)/minutes.tsv
# $(call minutes,FOLDER): the minutes of each step (of its last run, when a step ran again) and their sum.
minutes = awk -F'\t' '{ if (!($$1 in m)) order[++n] = $$1; m[$$1] = ($$3 - $$2) / 60 } \
	END { for (i = 1; i <= n; i++) { t += m[order[i]]; printf "  %-60s %5.1f min\n", order[i], m[order[i]] } \
	      printf "  %-60s %5.1f min\n", "all steps above", t }' $(1)/minutes.tsv

$(MADE)/town: | $(STAMP)
	@echo "== the synthetic town (bev2pr synth): the default world, 800×450"
	@mkdir -p $(MADE) $(DEMO)
	@$(call timed,$(DEMO),town (bev2pr synth),$(BEV2PR) synth --out data/synth --preview $(DEMO)/town.png --overwrite)
	@touch $@

$(MADE)/index: $(MADE)/town
	@echo "== its VPR-NuScenes index (bev2pr index)"
	@$(call timed,$(DEMO),index (bev2pr index),$(BEV2PR) index --dataroot data/synth --out data/synth-index --overwrite)
	@touch $@

# $(call recipe_guard,FOLDER): refuse FOLDER when it holds runs of other recipe files than today's. The stamp is
# rewritten only when the files' content changes (a checkout that only touches them retrains nothing).
define recipe_guard
$(1)/.done/recipe: $(RECIPE_FILES)
	@mkdir -p $(1)/.done
	@if [ -d $(1)/bev_synthetic ] && ! sha256sum --quiet -c $$@ 2>/dev/null; then \
		echo "make: $(1)/ holds runs of other recipe files than $(RECIPE_FILES) today; move it away, or give \
another folder (make $(if $(findstring demo,$(1)),demo DEMO,reproduce REPRODUCE)=runs/<new folder>)"; exit 2; fi
	@sha256sum $(RECIPE_FILES) > $$@.tmp && if cmp -s $$@.tmp $$@; then rm $$@.tmp; else mv $$@.tmp $$@; fi
endef
$(eval $(call recipe_guard,$(DEMO)))

# $(call stage1,FOLDER,SEED): Stage I of seed SEED (the weights' and the data's draws; its config's own when empty) in
# FOLDER/bev_synthetic/version_N
# (N = SEED, else 0), then its BEV maps of the whole test split (the report pools them, untrained).
define stage1
$(1)/.done/stage1-$(or $(2),0): $(MADE)/index $(1)/.done/recipe
	@echo "== Stage I, camera to BEV ($(SYNTH)/bev_pretrain.yaml$(if $(2),$(comma) seed $(2))), then its BEV maps of the test split"
	@$$(call timed,$(1),Stage I $(or $(2),0) (bev2pr bev fit),$(BEV2PR) bev fit --config $(SYNTH)/bev_pretrain.yaml \
		--trainer.logger.init_args.save_dir=$(1) --trainer.logger.init_args.version=$(or $(2),0) \
		$(if $(2),--seed_everything=$(2) --data.seed=$(2)) \
		$$$$(test -f $(1)/bev_synthetic/version_$(or $(2),0)/checkpoints/last.ckpt && \
		     echo --ckpt_path=$(1)/bev_synthetic/version_$(or $(2),0)/checkpoints/last.ckpt))
	@$$(call timed,$(1),Stage I $(or $(2),0) maps of the test split (bev2pr bev predict),$(BEV2PR) bev predict \
		--config $(SYNTH)/bev_pretrain.yaml --trainer.logger.init_args.save_dir=$(1) \
		--trainer.logger.init_args.version=$(or $(2),0) --ckpt_path=$(1)/bev_synthetic/version_$(or $(2),0)/checkpoints/last.ckpt)
	@touch $$@
endef
comma := ,

# $(call stage2,FOLDER,STAGE I SEED,CONFIG,SEED): fit CONFIG on that Stage I with seed SEED (the weights' and the
# tuples' draws) into FOLDER/CONFIG[-stage1_S]/version_SEED, then the test split's descriptors from its best
# checkpoint (vpr predict).
# The report computes their recall@k, the numbers `vpr test` prints, so `vpr test` is not run (0.7 minutes a row).
define stage2
$(1)/.done/$(3)-$(or $(2),0)-$(4): $(1)/.done/stage1-$(or $(2),0)
	@echo "== Stage II, $(3), seed $(4)"
	@$$(call timed,$(1),$(3) seed $(4)$(if $(2), on Stage I $(2)) (bev2pr vpr fit),$(BEV2PR) vpr fit --config $(SYNTH)/$(3).yaml \
		--trainer.logger.init_args.save_dir=$(1) --trainer.logger.init_args.name=$(3)$(if $(2),-stage1_$(2)) \
		--trainer.logger.init_args.version=$(4) --seed_everything=$(4) --data.seed=$(4) \
		--model.stage1_checkpoint=$(1)/bev_synthetic/version_$(or $(2),0)/checkpoints/last.ckpt --checkpoint.filename=best \
		$$$$(test -f $(1)/$(3)$(if $(2),-stage1_$(2))/version_$(4)/checkpoints/last.ckpt && \
		     echo --ckpt_path=$(1)/$(3)$(if $(2),-stage1_$(2))/version_$(4)/checkpoints/last.ckpt))
	@$$(call timed,$(1),$(3) seed $(4)$(if $(2), on Stage I $(2)) test descriptors (bev2pr vpr predict),$(BEV2PR) vpr predict \
		--config $(SYNTH)/$(3).yaml --trainer.logger.init_args.save_dir=$(1) \
		--trainer.logger.init_args.name=$(3)$(if $(2),-stage1_$(2)) --trainer.logger.init_args.version=$(4) \
		--model.stage1_checkpoint=$(1)/bev_synthetic/version_$(or $(2),0)/checkpoints/last.ckpt \
		--ckpt_path=$(1)/$(3)$(if $(2),-stage1_$(2))/version_$(4)/checkpoints/best.ckpt --data.predict_split=test)
	@touch $$@
endef

$(eval $(call stage1,$(DEMO),$(DEMO_STAGE1_SEED)))
$(foreach seed,$(DEMO_SEEDS),$(foreach c,$(STAGE2_CONFIGS),$(eval $(call stage2,$(DEMO),$(DEMO_STAGE1_SEED),$(c),$(seed)))))
DEMO_ROWS := $(foreach c,$(STAGE2_CONFIGS),$(foreach seed,$(DEMO_SEEDS),$(DEMO)/$(c)-stage1_$(DEMO_STAGE1_SEED)/version_$(seed)))

$(DEMO)/report/results.md: $(foreach c,$(STAGE2_CONFIGS),$(foreach s,$(DEMO_SEEDS),$(DEMO)/.done/$(c)-$(DEMO_STAGE1_SEED)-$(s)))
	@echo "== the report: mean ± std, Δ per seed, the training-free references, the verdict (bev2pr report)"
	@$(call timed,$(DEMO),report (bev2pr report),$(BEV2PR) report $(DEMO_ROWS) \
		--stage1 $(DEMO)/bev_synthetic/version_$(DEMO_STAGE1_SEED) \
		--claim $(CLAIM) --out $(DEMO)/report --overwrite > /dev/null)

demo: $(DEMO)/report/results.md
	@echo "Synthetic town, test split. Both rows of a seed share one frozen Stage I bottom: w/o BEV is the paper's"
	@echo "Table 4 row 2 (no structural stream), w/ BEV is row 4 (BEV2PR); their delta is the structural stream's own."
	@sed -n '/^Each run and/,/^Every run/p' $(DEMO)/report/results.md | sed '$$d'
	@echo "Minutes of each step on this machine (install not included):"
	@$(call minutes,$(DEMO))
	@echo "everything is in $(DEMO)/: report/results.md (every run, pictures), tensorboard --logdir $(DEMO)"

# --- make reproduce: the README's headline, 3 Stage I seeds × 3 Stage II seeds of the same recipe -------------
# Same steps as make demo, in runs/reproduce/; the report checks CLAIM and says whether the measured mean lies
# within the claim's std. None of these seeds was used while the recipe was tuned (docs/experiments.md).
REPRODUCE ?= runs/reproduce
REPRODUCE_STAGE1_SEEDS ?= 31 32 33
REPRODUCE_SEEDS ?= 41 42 43
$(eval $(call recipe_guard,$(REPRODUCE)))
$(foreach s1,$(REPRODUCE_STAGE1_SEEDS),$(eval $(call stage1,$(REPRODUCE),$(s1))))
$(foreach s1,$(REPRODUCE_STAGE1_SEEDS),$(foreach seed,$(REPRODUCE_SEEDS),$(foreach c,$(STAGE2_CONFIGS),\
	$(eval $(call stage2,$(REPRODUCE),$(s1),$(c),$(seed))))))
REPRODUCE_ROWS := $(foreach c,$(STAGE2_CONFIGS),$(foreach s1,$(REPRODUCE_STAGE1_SEEDS),$(foreach seed,$(REPRODUCE_SEEDS),\
	$(REPRODUCE)/$(c)-stage1_$(s1)/version_$(seed))))

$(REPRODUCE)/report/results.md: $(foreach c,$(STAGE2_CONFIGS),$(foreach s1,$(REPRODUCE_STAGE1_SEEDS),\
		$(foreach s,$(REPRODUCE_SEEDS),$(REPRODUCE)/.done/$(c)-$(s1)-$(s))))
	@echo "== the report, with the claim's verdict (bev2pr report --claim)"
	@$(call timed,$(REPRODUCE),report (bev2pr report),$(BEV2PR) report $(REPRODUCE_ROWS) \
		--stage1 $(foreach s1,$(REPRODUCE_STAGE1_SEEDS),$(REPRODUCE)/bev_synthetic/version_$(s1)) \
		--claim $(CLAIM) --out $(REPRODUCE)/report --overwrite > /dev/null)

# The town and the index are shared with make demo (their minutes go to runs/demo/minutes.tsv).
reproduce: $(REPRODUCE)/report/results.md
	@sed -n '/^Each run and/,/^Every run/p' $(REPRODUCE)/report/results.md | sed '$$d'
	@echo "Minutes of each step on this machine:"
	@$(call minutes,$(REPRODUCE))
	@echo "everything is in $(REPRODUCE)/ (report/results.md: every run, pictures)"

bench: install
	$(PY) benchmarks/aggregators.py

clean:
	rm -rf $(VENV) $(FLOORS_VENV) build dist src/*.egg-info .pytest_cache .ruff_cache
