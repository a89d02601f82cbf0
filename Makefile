# Two commands: `make repro` (the main job) and `make test` (the test suite).
# Each creates and fills .venv if it is missing. torch is installed first, pinned, so that
# no unpinned multi-GB CUDA build is pulled in as someone else's dependency.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
TORCH  := torch==2.13.0
STAMP  := $(VENV)/.installed

.PHONY: repro test lint venv clean table4 sweeps single-agent pool-6k pool-6k-300 pool-6k-75 pool-3k-75 pool-3k-150

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON) on PATH (or: make PYTHON=python3)"; exit 1; }
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet $(TORCH)
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

repro: $(STAMP)
	test -d .dvc || $(BIN)/dvc init --no-scm --quiet 2>/dev/null || $(BIN)/dvc init --quiet
	PATH=$(abspath $(BIN)):$$PATH $(BIN)/dvc repro

test: $(STAMP)
	$(BIN)/python -m pytest -q

# The long evidence runs (never part of `dvc repro`): each line one `dvc exp` experiment over
# params.seeds, queued, run one at a time, then rendered into README.md by `decamp results`.
DVC    := PATH=$(abspath $(BIN)):$$PATH $(BIN)/dvc
QUEUE  := $(DVC) exp run --queue
RUNALL := $(DVC) exp run --run-all --jobs 1
RESULTS := PATH=$(abspath $(BIN)):$$PATH $(BIN)/decamp results --experiments
SHOW   := $(DVC) exp show --md --drop '^(data|models|dvclive|metrics/seeds)' --only-changed

# $(call POOL,NAME,OVERRIDES): queue one experiment over params.seeds (SEEDS='[3,4,5]' runs
# other seeds, as NAME-seeds), run it, show its changed metrics.
define POOL
$(QUEUE) -n $(1)$(if $(SEEDS),-seeds) $(2) $(if $(SEEDS),-S 'seeds=$(SEEDS)')
$(RUNALL)
$(SHOW)
endef

table4: $(STAMP)
	$(QUEUE) -n table4-as  -S pretrain.alignment=true  -S pretrain.spatial=true  -S pretrain.motion=false
	$(QUEUE) -n table4-am  -S pretrain.alignment=true  -S pretrain.spatial=false -S pretrain.motion=true
	$(QUEUE) -n table4-sm  -S pretrain.alignment=false -S pretrain.spatial=true  -S pretrain.motion=true
	$(QUEUE) -n table4-all -S pretrain.alignment=true  -S pretrain.spatial=true  -S pretrain.motion=true
	$(RUNALL)
	$(RESULTS)

# The default's own values (label fraction 0.1, 3 epochs) are not re-run: their rows come
# from the workspace (`dvc repro`'s metrics), marked "(default)".
sweeps: $(STAMP)
	for f in 0.05 0.25 0.5; do $(QUEUE) -n labels-$$f -S finetune.label_fraction=$$f; done
	for e in 1 6; do $(QUEUE) -n budget-$$e -S pretrain.epochs=$$e; done
	$(RUNALL)
	$(RESULTS)

# The label-scarce pool: 6,000 scenes pre-trained on, 150 (2.5 %) labelled; ~23 min on
# 2 cores for the three seeds. Its per-seed numbers: metrics/eval_detail.json of the experiment.
pool-6k: $(STAMP)
	$(QUEUE) -n pool-6k -S data.synthetic.train=6000 -S finetune.label_fraction=0.025
	$(RUNALL)
	$(SHOW)

# The same pool with 300 (5 %) labelled: pre-training pays on every seed measured (Findings);
# ~28 min on 2 cores for three seeds. SEEDS='[3,4,5]' runs other seeds (params.seeds).
pool-6k-300: $(STAMP)
	$(call POOL,pool-6k-300,-S data.synthetic.train=6000 -S finetune.label_fraction=0.05)

# The same pool with 75 (1.25 %) labelled: +8.6 % +- 0.4 on seeds 3-5 with stage commands (one
# thread), but +6.1 % +- 2.3 (+2.9 / +8.4 / +6.9 %) through this target (SEEDS='[3,4,5]', two
# threads; Findings): with 75 labels a run is not stable to the thread count, and both models
# lose to constant velocity on ActorMR. 24 min 40 s on 2 cores for three seeds.
pool-6k-75: $(STAMP)
	$(call POOL,pool-6k-75,-S data.synthetic.train=6000 -S finetune.label_fraction=0.0125)

# 3,000 scenes pre-trained on for 4 epochs at batch 16 (748 steps), 75 (2.5 %) labelled; 17 min
# for three seeds on 2 shared cores: +8.2 % on seeds 0-2 (stage commands) but +4.3 % +- 2.8 on
# seeds 3-5 through DVC (Findings), so not a budget that shows the >= 5 % target.
# SEEDS='[3,4,5]' runs other seeds.
POOL_3K := -S data.synthetic.train=3000 -S pretrain.batch_size=16 -S pretrain.epochs=4
pool-3k-75: $(STAMP)
	$(call POOL,pool-3k-75,$(POOL_3K) -S finetune.label_fraction=0.025)

# The same 3,000-scene pre-training with the default's 150 labelled (5 %), through DVC, ~17.5 min
# for three seeds on the quiet 2 cores: seeds 0-2 +9.3 % +- 3.6 (+14.2 / +5.5 / +8.2 %), seeds
# never tried (SEEDS='[3,4,5]') +9.4 % +- 2.8 (+5.4 / +10.6 / +12.1 %): every seed >= +5 %. The
# cheapest budget verified on new seeds (Findings).
pool-3k-150: $(STAMP)
	$(call POOL,pool-3k-150,$(POOL_3K) -S finetune.label_fraction=0.05)

single-agent: $(STAMP)
	$(QUEUE) -n single-agent -S finetune.task=single_agent
	$(RUNALL)
	$(RESULTS)

lint: $(STAMP)
	$(BIN)/ruff check decamp tests stages
	$(BIN)/mypy decamp

clean:
	rm -rf $(VENV)
