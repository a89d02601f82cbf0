# Two commands: `make repro` (the main job) and `make test` (the test suite).
# Each creates and fills .venv if it is missing. torch is installed first, pinned, so that
# no unpinned multi-GB CUDA build is pulled in as someone else's dependency.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
TORCH  := torch==2.13.0
STAMP  := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test

.PHONY: repro test lint venv clean restore paper gpu-smoke results table4 sweeps single-agent mask-ratios untried pool-3k-150 pool-6k pool-6k-300 pool-6k-300-long pool-6k-75 pool-3k-75 expout

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON) on PATH (or: make PYTHON=python3)"; exit 1; }
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet $(TORCH)
	$(BIN)/pip install --quiet -e .
	touch $(STAMP)

# The test extra (pytest, moto, ruff, mypy) only for `make test` and `make lint`: `make repro`
# does not need it (~40 s of pip on a fresh clone).
$(TEST_STAMP): $(STAMP)
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(TEST_STAMP)

venv: $(STAMP)

repro: $(STAMP)
	test -d .dvc || $(BIN)/dvc init --no-scm --quiet 2>/dev/null || $(BIN)/dvc init --quiet
	PATH=$(abspath $(BIN)):$$PATH $(BIN)/dvc repro

test: $(TEST_STAMP)
	$(BIN)/python -m pytest -q

# The long evidence runs (never part of `dvc repro`): each line one `dvc exp` experiment over
# params.seeds, queued, run one at a time; then `decamp results` snapshots the experiments
# (`dvc exp show --json`, not committed by DVC) into metrics/experiments.json and regenerates
# every table of README.md and docs/ from the committed files. What each run found:
# docs/findings.md.
DVC    := PATH=$(abspath $(BIN)):$$PATH $(BIN)/dvc
QUEUE  := $(DVC) exp run --queue
RUNALL := $(DVC) exp run --run-all --jobs 1
RENDER := PATH=$(abspath $(BIN)):$$PATH $(BIN)/decamp results
RESULTS := $(RENDER) --save-experiments metrics/experiments.json
SHOW_ARGS := exp show --only-changed --md --drop '^(data|models|dvclive|metrics/seeds)'
SHOW   := $(DVC) $(SHOW_ARGS)

# $(call EXP,NAME,OVERRIDES): one experiment over params.seeds in the workspace, then the
# workspace put back to HEAD (params, lock, metrics and plots from git; models, stores and
# checkpoints from the cache), also when the run fails. In the workspace rather than a queue's
# temporary copy: that copy lacks the uncached raw splits (`cache: false`), so each queued
# experiment downloaded them again (all of AV2 with data.source=av2); here an experiment runs
# only the stages its overrides touch. For the tables, which keep the default's data.
RESTORE = git checkout HEAD -- $(WORKSPACE_PATHS) && $(DVC) checkout --force --quiet
# The restore overwrites these paths with HEAD's, so an experiment refuses to start while they
# hold uncommitted edits (they would be lost).
WORKSPACE_PATHS := params.yaml dvc.lock metrics plots dvclive
CLEAN_CHECK := git diff --quiet HEAD -- $(WORKSPACE_PATHS) || { echo "uncommitted changes in $(WORKSPACE_PATHS) (git diff HEAD): commit or stash them first; the experiment's restore would overwrite them"; exit 1; }
EXP = ( $(CLEAN_CHECK); $(DVC) exp run -n $(1) $(2); rc=$$?; $(RESTORE) && exit $$rc )

# After a `dvc exp run` in the workspace (the README's, or a target stopped midway): the
# workspace back to HEAD, as EXP leaves it.
restore:
	$(RESTORE)

# $(call POOL,NAME,OVERRIDES): queue one experiment over params.seeds (SEEDS='[3,4,5]' runs
# other seeds, as NAME-seeds), run it, show its changed metrics, regenerate the tables.
define POOL
$(QUEUE) -n $(1)$(if $(SEEDS),-seeds) $(2) $(if $(SEEDS),-S 'seeds=$(SEEDS)')
$(RUNALL)
$(SHOW)
$(RESULTS)
endef

# Every generated block of README.md and docs/*.md, from the committed files only.
results: $(STAMP)
	$(RENDER)

table4: $(STAMP)
	$(call EXP,table4-as,-S pretrain.alignment=true  -S pretrain.spatial=true  -S pretrain.motion=false)
	$(call EXP,table4-am,-S pretrain.alignment=true  -S pretrain.spatial=false -S pretrain.motion=true)
	$(call EXP,table4-sm,-S pretrain.alignment=false -S pretrain.spatial=true  -S pretrain.motion=true)
	$(call EXP,table4-all,-S pretrain.alignment=true  -S pretrain.spatial=true  -S pretrain.motion=true)
	$(RESULTS)

# The default's own values (label fraction 0.1, 3 epochs) are not re-run: their rows come
# from the commit the sweep ran on (its committed `dvc repro` metrics), marked "(default)".
sweeps: $(STAMP)
	for f in 0.05 0.25 0.5; do $(call EXP,labels-$$f,-S finetune.label_fraction=$$f) || exit 1; done
	for e in 1 6; do $(call EXP,budget-$$e,-S pretrain.epochs=$$e) || exit 1; done
	$(RESULTS)

# The budget that paid most on the seeds it was chosen on (+6.4 % on 0-2, +2.7 % on 3-8;
# docs/findings.md), too long for the default: 3,000 scenes pre-trained on for 4 epochs at
# batch 16 (748 steps), 150 (5 %) labelled. ~38 min for three seeds on 2 cores (a fresh
# clone's `make repro` at these keys: 38 min 10 s).
PRETRAIN_748 := -S pretrain.epochs=4 -S pretrain.batch_size=16
POOL_3K_150 := $(PRETRAIN_748) -S data.synthetic.train=3000 -S finetune.label_fraction=0.05
pool-3k-150: $(STAMP)
	$(call POOL,pool-3k-150,$(POOL_3K_150))

# The default on seeds nobody tuned on (3-8), natively and, on a CPU with AVX-512, with the
# numerics of an AVX2-only CPU (AMD EPYC: the same commit's results differed across CPUs by
# about the old default's gain). On an AVX2-only CPU those settings are its native numerics,
# so the AVX2 pair is skipped there. Runs in temporary workspaces one after another (~23 min
# each on 2 cores of the EPYC), since a queued experiment does not inherit the environment.
# `make untried UNTRIED_SET='-S ...'` runs another budget on them.
AVX2_ENV := ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 MKL_ENABLE_INSTRUCTIONS=AVX2 \
	NPY_DISABLE_CPU_FEATURES=X86_V4
HAS_AVX512 := $(shell grep -qsw avx512f /proc/cpuinfo && echo yes)
UNTRIED_SET ?=
untried: $(STAMP)
	$(DVC) exp run --temp -n seeds-345 $(UNTRIED_SET) -S 'seeds=[3,4,5]'
	$(DVC) exp run --temp -n seeds-678 $(UNTRIED_SET) -S 'seeds=[6,7,8]'
ifeq ($(HAS_AVX512),yes)
	$(AVX2_ENV) $(DVC) exp run --temp -n avx2-seeds-345 $(UNTRIED_SET) -S 'seeds=[3,4,5]'
	$(AVX2_ENV) $(DVC) exp run --temp -n avx2-seeds-678 $(UNTRIED_SET) -S 'seeds=[6,7,8]'
endif
	$(RESULTS)

# Other pools: more or fewer unlabelled scenes pre-trained on, few labelled
# (docs/findings.md). Times are for three seeds on 2 CPU cores. SEEDS='[3,4,5]' runs other
# seeds (params.seeds). The 6,000-scene pools keep the pre-training they were recorded with
# (the default's 3 epochs at batch 32: 561 steps at 6,000 scenes).
POOL_6K := -S data.synthetic.train=6000
# 6,000 scenes, 150 (2.5 %) labelled; ~23 min.
pool-6k: $(STAMP)
	$(call POOL,pool-6k,$(POOL_6K) -S finetune.label_fraction=0.025)

# 6,000 scenes, 300 (5 %) labelled; ~28 min.
pool-6k-300: $(STAMP)
	$(call POOL,pool-6k-300,$(POOL_6K) -S finetune.label_fraction=0.05)

# 6,000 scenes, 300 labelled, pool-3k-150's pre-training (4 epochs at batch 16: 1,500 steps).
# The budget that held on an AVX2-only CPU's untried seed (+5.1 %); ~60-90 min.
pool-6k-300-long: $(STAMP)
	$(call POOL,pool-6k-300-long,$(PRETRAIN_748) -S data.synthetic.train=6000 -S finetune.label_fraction=0.05)

# 6,000 scenes, 75 (1.25 %) labelled; ~25 min. Not stable to the thread count.
pool-6k-75: $(STAMP)
	$(call POOL,pool-6k-75,$(POOL_6K) -S finetune.label_fraction=0.0125)

# 3,000 scenes, pool-3k-150's pre-training, 75 (2.5 %) labelled; ~35 min.
pool-3k-75: $(STAMP)
	$(call POOL,pool-3k-75,$(PRETRAIN_748) -S data.synthetic.train=3000 -S finetune.label_fraction=0.025)

# The paper's Table V direction: the history mask ratio r1 (the default's 0.3 is not re-run).
mask-ratios: $(STAMP)
	for r in 0.1 0.5; do $(call EXP,mask-history-$$r,-S mask.history=$$r) || exit 1; done
	$(RESULTS)

# The paper's Table II on the default's seeds, on three seeds nobody tuned on, with half the
# labels (150 focal tracks), and on the previous default's 1,500-scene pool (150 labelled);
# ~50 min on 2 cores (10, 23 with seeds 3-5's data and pre-training, 7 and ~10 min).
SINGLE_AGENT := -S finetune.task=single_agent
single-agent: $(STAMP)
	$(call EXP,single-agent,$(SINGLE_AGENT))
	$(call EXP,single-agent-seeds-345,$(SINGLE_AGENT) -S 'seeds=[3,4,5]')
	$(call EXP,single-agent-labels-0.05,$(SINGLE_AGENT) -S finetune.label_fraction=0.05)
	$(call EXP,single-agent-pool-1.5k,$(SINGLE_AGENT) -S data.synthetic.train=1500)
	$(RESULTS)

# The README's console block (EXPOUT): `dvc exp run -S mask.history=0.5` in the workspace
# (~6 min), `dvc metrics diff` and `dvc exp show` recorded in metrics/console/expout.txt, the
# workspace put back to HEAD (params, lock, metrics, plots; models and data from the cache),
# then the block regenerated. Run it after the default's baseline is committed.
EXPOUT := metrics/console/expout.txt
expout: $(STAMP)
	$(CLEAN_CHECK)
	$(DVC) exp run -S mask.history=0.5
	{ echo "# \`make expout\` on \`$$(git rev-parse --short HEAD)\`: \`dvc exp run -S mask.history=0.5\`" \
	  "over the default's seeds; the HEAD column is the committed default."; \
	  echo '$$ dvc metrics diff'; $(DVC) metrics diff; \
	  echo "$$ dvc $(SHOW_ARGS)"; $(SHOW); } > $(EXPOUT).tmp-make
	$(RESTORE)
	mv $(EXPOUT).tmp-make $(EXPOUT)
	$(RENDER)

# The paper's setting (decamp/presets.py) as one DVC experiment on real AV2, on the GPUs the
# training stages find (torchrun, one rank per GPU). The AV2 bucket by default; a local copy:
# make paper PAPER_SET='-S data.source=local -S data.path=/data/av2/motion-forecasting'
PAPER_SET ?=
paper: $(STAMP)
	eval "$(DVC) exp run -n paper $$($(BIN)/decamp preset paper) $(PAPER_SET)"

# Five minutes on the visible GPUs: the paper-sized model for 2 epochs of each stage on the
# embedded data (bf16), a kill and a resume, GPU evaluation; prints one JSON line. Fails at
# once on a machine without CUDA.
GPU_SMOKE_DIR ?= gpu-smoke
gpu-smoke: $(STAMP)
	$(BIN)/decamp bench gpu-smoke --work $(GPU_SMOKE_DIR)

lint: $(TEST_STAMP)
	$(BIN)/ruff check decamp tests stages
	$(BIN)/mypy decamp

clean:
	rm -rf $(VENV)
