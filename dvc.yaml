# The decamp pipeline. Each stage is one `decamp <command>`; training stages go through
# stages/train.py (torchrun with one process per GPU, a plain process without GPUs).
#
# Every seed of `seeds` (params.yaml) runs its own chain: data -> masks -> pre-training ->
# fine-tuning (pre-trained and scratch) -> evaluation, with data, mask and model seeds all set
# to it (`--seed`). `summarize` folds the seeds into mean ± std (metrics/eval.json, the
# declared metrics). The test split and the submission use the first seed.
#
# Param keys are listed exactly, so an experiment re-runs only what it touches (a mask ratio
# re-runs mask -> pretrain -> finetune-pretrained -> evaluate -> summarize of every seed).
#
# Code deps are files, exactly the ones a stage's command runs: decamp/cli.py and its
# module-level imports, the command function's own imports, and every decamp module they
# import in turn, function-level imports included (package __init__.py files too; the
# training stages add stages/train.py and decamp/__main__.py). tests/test_dvc_deps.py derives
# that set from the import graph and fails, naming (stage, module), when a list misses one or
# holds one more. Files rather than one folder per layer: an edit re-runs only the stages
# that import the file (a change to decamp/data/download.py or dataset.py does not re-run
# every transform, nor decamp/bench/model.py the trainings). The cost is longer lists, kept
# right by that test; an edit to cli.py or params.py re-runs every stage.
stages:
  # The data: download -> manifest -> transform, per split. A synthetic source is a world per
  # seed (the matrix stages, data/s<seed>/...); a real data set (data.source local or av2) does
  # not depend on the seed and is downloaded, transformed and stored once (the *-shared stages,
  # data/raw, data/scenes), whatever the number of seeds: each seed's store is then a pointer
  # to that one store (decamp.data.store.write_pointer). The stages of the other scope write
  # placeholders (--scope; decamp.choices.DataScope).
  #
  # The raw split directories are no DVC outputs: DVC would stat every raw file on every
  # `dvc status` (AV2: 500k files, ~4 min) and hash each one. The download's output is a small
  # record (<split>.download.json); the manifest stage, run on every repro (always_changed:
  # only it can see files change under DVC), stats the files, hashes the changed ones and
  # writes <split>.manifest.tsv (every file's name, size and MD5), which the transform depends
  # on (decamp.data.manifest).
  download:
    matrix:
      seed: ${seeds}
      split: [train, val]
    cmd: >-
      decamp download --scope seed --split ${item.split} --seed ${item.seed}
      --out data/s${item.seed}/raw/${item.split} --no-progress
    deps:
      - decamp/__init__.py
      - decamp/atomic.py
      - decamp/choices.py
      - decamp/cli.py
      - decamp/constants.py
      - decamp/data/__init__.py
      - decamp/data/av2io.py
      - decamp/data/download.py
      - decamp/data/manifest.py
      - decamp/data/synthetic/__init__.py
      - decamp/data/synthetic/agents.py
      - decamp/data/synthetic/arrays.py
      - decamp/data/synthetic/constants.py
      - decamp/data/synthetic/driver.py
      - decamp/data/synthetic/frame.py
      - decamp/data/synthetic/maps.py
      - decamp/data/synthetic/pedestrians.py
      - decamp/data/synthetic/roads.py
      - decamp/data/synthetic/routes.py
      - decamp/data/synthetic/scenario.py
      - decamp/data/synthetic/tracks.py
      - decamp/data/synthetic/writer.py
      - decamp/geometry.py
      - decamp/params.py
      - decamp/workers.py
    params:
      - data.source
      - data.path
      - data.limit
      - data.synthetic.${item.split}
      - data.bucket
      - data.endpoint
    outs:
      - data/s${item.seed}/raw/${item.split}.download.json:
          cache: false   # the raw tree beside it is no DVC output (decamp.data.manifest)

  download-shared:
    foreach: [train, val]
    do:
      cmd: decamp download --scope shared --split ${item} --out data/raw/${item} --no-progress
      deps:
        - decamp/__init__.py
        - decamp/atomic.py
        - decamp/choices.py
        - decamp/cli.py
        - decamp/constants.py
        - decamp/data/__init__.py
        - decamp/data/av2io.py
        - decamp/data/download.py
        - decamp/data/manifest.py
        - decamp/data/synthetic/__init__.py
        - decamp/data/synthetic/agents.py
        - decamp/data/synthetic/arrays.py
        - decamp/data/synthetic/constants.py
        - decamp/data/synthetic/driver.py
        - decamp/data/synthetic/frame.py
        - decamp/data/synthetic/maps.py
        - decamp/data/synthetic/pedestrians.py
        - decamp/data/synthetic/roads.py
        - decamp/data/synthetic/routes.py
        - decamp/data/synthetic/scenario.py
        - decamp/data/synthetic/tracks.py
        - decamp/data/synthetic/writer.py
        - decamp/geometry.py
        - decamp/params.py
        - decamp/workers.py
      params:
        - data.source
        - data.path
        - data.limit
        - data.bucket
        - data.endpoint
      outs:
        - data/raw/${item}.download.json:
            cache: false

  download-test:
    cmd: decamp download --split test --seed ${seeds[0]} --out data/test/raw --no-progress
    deps:
      - decamp/__init__.py
      - decamp/atomic.py
      - decamp/choices.py
      - decamp/cli.py
      - decamp/constants.py
      - decamp/data/__init__.py
      - decamp/data/av2io.py
      - decamp/data/download.py
      - decamp/data/manifest.py
      - decamp/data/synthetic/__init__.py
      - decamp/data/synthetic/agents.py
      - decamp/data/synthetic/arrays.py
      - decamp/data/synthetic/constants.py
      - decamp/data/synthetic/driver.py
      - decamp/data/synthetic/frame.py
      - decamp/data/synthetic/maps.py
      - decamp/data/synthetic/pedestrians.py
      - decamp/data/synthetic/roads.py
      - decamp/data/synthetic/routes.py
      - decamp/data/synthetic/scenario.py
      - decamp/data/synthetic/tracks.py
      - decamp/data/synthetic/writer.py
      - decamp/geometry.py
      - decamp/params.py
      - decamp/workers.py
    params:
      - data.source
      - data.path
      - data.limit
      - data.synthetic.test
      - data.bucket
      - data.endpoint
    outs:
      - data/test/raw.download.json:
          cache: false

  manifest:
    matrix:
      seed: ${seeds}
      split: [train, val]
    cmd: decamp manifest --raw data/s${item.seed}/raw/${item.split}
    always_changed: true
    deps:
      - data/s${item.seed}/raw/${item.split}.download.json
      - decamp/__init__.py
      - decamp/atomic.py
      - decamp/choices.py
      - decamp/cli.py
      - decamp/constants.py
      - decamp/data/__init__.py
      - decamp/data/manifest.py
      - decamp/params.py
    outs:
      - data/s${item.seed}/raw/${item.split}.manifest.tsv:
          cache: false

  manifest-shared:
    foreach: [train, val]
    do:
      cmd: decamp manifest --raw data/raw/${item}
      always_changed: true
      deps:
        - data/raw/${item}.download.json
        - decamp/__init__.py
        - decamp/atomic.py
        - decamp/choices.py
        - decamp/cli.py
        - decamp/constants.py
        - decamp/data/__init__.py
        - decamp/data/manifest.py
        - decamp/params.py
      outs:
        - data/raw/${item}.manifest.tsv:
            cache: false

  manifest-test:
    cmd: decamp manifest --raw data/test/raw
    always_changed: true
    deps:
      - data/test/raw.download.json
      - decamp/__init__.py
      - decamp/atomic.py
      - decamp/choices.py
      - decamp/cli.py
      - decamp/constants.py
      - decamp/data/__init__.py
      - decamp/data/manifest.py
      - decamp/params.py
    outs:
      - data/test/raw.manifest.tsv:
          cache: false

  transform:
    matrix:
      seed: ${seeds}
      split: [train, val]
    cmd: >-
      decamp transform --scope seed --split ${item.split}
      --raw data/s${item.seed}/raw/${item.split} --shared data/scenes/${item.split}
      --out data/s${item.seed}/scenes/${item.split} --no-progress
    deps:
      - data/s${item.seed}/raw/${item.split}.manifest.tsv
      - data/scenes/${item.split}
      - decamp/__init__.py
      - decamp/atomic.py
      - decamp/choices.py
      - decamp/cli.py
      - decamp/constants.py
      - decamp/data/__init__.py
      - decamp/data/av2io.py
      - decamp/data/checksums.py
      - decamp/data/store.py
      - decamp/data/transform.py
      - decamp/geometry.py
      - decamp/params.py
      - decamp/workers.py
    params: &transform_params
      - data.source
      - transform.radius
      - transform.lane_points
      - transform.drop_offroad
      - transform.offroad_distance
      - transform.chunk_scenes
      - transform.shard_chunks
      - transform.max_track_rows
      - transform.max_track_bytes
      - transform.max_map_bytes
    outs:
      - data/s${item.seed}/scenes/${item.split}

  transform-shared:
    foreach: [train, val]
    do:
      cmd: >-
        decamp transform --scope shared --split ${item} --raw data/raw/${item}
        --out data/scenes/${item} --no-progress
      deps:
        - data/raw/${item}.manifest.tsv
        - decamp/__init__.py
        - decamp/atomic.py
        - decamp/choices.py
        - decamp/cli.py
        - decamp/constants.py
        - decamp/data/__init__.py
        - decamp/data/av2io.py
        - decamp/data/checksums.py
        - decamp/data/store.py
        - decamp/data/transform.py
        - decamp/geometry.py
        - decamp/params.py
        - decamp/workers.py
      params: *transform_params
      outs:
        - data/scenes/${item}

  transform-test:
    cmd: decamp transform --split test --raw data/test/raw --out data/test/scenes --no-progress
    deps:
      - data/test/raw.manifest.tsv
      - decamp/__init__.py
      - decamp/atomic.py
      - decamp/choices.py
      - decamp/cli.py
      - decamp/constants.py
      - decamp/data/__init__.py
      - decamp/data/av2io.py
      - decamp/data/checksums.py
      - decamp/data/store.py
      - decamp/data/transform.py
      - decamp/geometry.py
      - decamp/params.py
      - decamp/workers.py
    params: *transform_params
    outs:
      - data/test/scenes

  mask:
    foreach: ${seeds}
    do:
      cmd: decamp mask --seed ${item} --scenes data/s${item}/scenes/train --out data/s${item}/masks
      deps:
        - data/s${item}/scenes/train
        - decamp/__init__.py
        - decamp/atomic.py
        - decamp/choices.py
        - decamp/cli.py
        - decamp/constants.py
        - decamp/data/__init__.py
        - decamp/data/checksums.py
        - decamp/data/masking.py
        - decamp/data/store.py
        - decamp/params.py
      params:
        - mask.history
        - mask.future
        - mask.lane
        - mask.span
        - mask.views
      outs:
        - data/s${item}/masks

  pretrain:
    foreach: ${seeds}
    do:
      cmd: >-
        python stages/train.py pretrain --seed ${item} --no-progress
        --scenes data/s${item}/scenes/train --masks data/s${item}/masks
        --val data/s${item}/scenes/val --checkpoints checkpoints/s${item}/pretrain
        --live dvclive/s${item}/pretrain --out models/s${item}/pretrain.pt
        --metrics metrics/seeds/s${item}/pretrain.json
      deps:
        - data/s${item}/scenes/train
        - data/s${item}/scenes/val
        - data/s${item}/masks
        - decamp/__init__.py
        - decamp/__main__.py
        - decamp/atomic.py
        - decamp/choices.py
        - decamp/cli.py
        - decamp/constants.py
        - decamp/data/__init__.py
        - decamp/data/batch.py
        - decamp/data/checksums.py
        - decamp/data/dataset.py
        - decamp/data/masking.py
        - decamp/data/store.py
        - decamp/distributed.py
        - decamp/model/__init__.py
        - decamp/model/calibration.py
        - decamp/model/embedders.py
        - decamp/model/encoder.py
        - decamp/model/forecast.py
        - decamp/model/health.py
        - decamp/model/inputs.py
        - decamp/model/layers.py
        - decamp/model/pretrain.py
        - decamp/model/shapes.py
        - decamp/params.py
        - decamp/train/__init__.py
        - decamp/train/checkpoint.py
        - decamp/train/loop.py
        - decamp/train/schedule.py
        - decamp/train/tasks.py
        - stages/train.py
      params:
        - model
        - pretrain
        - mask.history
        - mask.future
        - mask.lane
        - mask.span
        - eval.batch_size   # the val batch, and the health batch
      outs:
        - models/s${item}/pretrain.pt
        - checkpoints/s${item}/pretrain:
            # resume after a crash; a finished or changed run starts fresh. Cached (hard links,
            # no copy), so `dvc checkout` puts a workspace experiment's back to HEAD's
            # (Makefile: EXP) and the next experiment does not re-run this stage for them.
            persist: true
        - dvclive/s${item}/pretrain/plots:
            cache: false
        - metrics/seeds/s${item}/pretrain.json:
            cache: false

  finetune-pretrained:
    foreach: ${seeds}
    do:
      cmd: >-
        python stages/train.py finetune --init pretrained --seed ${item} --no-progress
        --pretrained models/s${item}/pretrain.pt --scenes data/s${item}/scenes/train
        --val data/s${item}/scenes/val --checkpoints checkpoints/s${item}/finetune-pretrained
        --live dvclive/s${item}/finetune-pretrained --out models/s${item}/finetune-pretrained.pt
        --metrics metrics/seeds/s${item}/finetune-pretrained.json
      deps:
        - models/s${item}/pretrain.pt
        - data/s${item}/scenes/train
        - data/s${item}/scenes/val
        - decamp/__init__.py
        - decamp/__main__.py
        - decamp/atomic.py
        - decamp/choices.py
        - decamp/cli.py
        - decamp/constants.py
        - decamp/data/__init__.py
        - decamp/data/batch.py
        - decamp/data/checksums.py
        - decamp/data/dataset.py
        - decamp/data/masking.py
        - decamp/data/store.py
        - decamp/distributed.py
        - decamp/model/__init__.py
        - decamp/model/calibration.py
        - decamp/model/embedders.py
        - decamp/model/encoder.py
        - decamp/model/forecast.py
        - decamp/model/health.py
        - decamp/model/inputs.py
        - decamp/model/layers.py
        - decamp/model/pretrain.py
        - decamp/model/shapes.py
        - decamp/params.py
        - decamp/train/__init__.py
        - decamp/train/checkpoint.py
        - decamp/train/loop.py
        - decamp/train/schedule.py
        - decamp/train/tasks.py
        - stages/train.py
      params:
        - model
        - finetune
        - eval.batch_size
      outs:
        - models/s${item}/finetune-pretrained.pt
        - checkpoints/s${item}/finetune-pretrained:
            persist: true
        - dvclive/s${item}/finetune-pretrained/plots:
            cache: false
        - metrics/seeds/s${item}/finetune-pretrained.json:
            cache: false

  finetune-scratch:
    foreach: ${seeds}
    do:
      cmd: >-
        python stages/train.py finetune --init scratch --seed ${item} --no-progress
        --scenes data/s${item}/scenes/train --val data/s${item}/scenes/val
        --checkpoints checkpoints/s${item}/finetune-scratch
        --live dvclive/s${item}/finetune-scratch --out models/s${item}/finetune-scratch.pt
        --metrics metrics/seeds/s${item}/finetune-scratch.json
      deps:
        - data/s${item}/scenes/train
        - data/s${item}/scenes/val
        - decamp/__init__.py
        - decamp/__main__.py
        - decamp/atomic.py
        - decamp/choices.py
        - decamp/cli.py
        - decamp/constants.py
        - decamp/data/__init__.py
        - decamp/data/batch.py
        - decamp/data/checksums.py
        - decamp/data/dataset.py
        - decamp/data/masking.py
        - decamp/data/store.py
        - decamp/distributed.py
        - decamp/model/__init__.py
        - decamp/model/calibration.py
        - decamp/model/embedders.py
        - decamp/model/encoder.py
        - decamp/model/forecast.py
        - decamp/model/health.py
        - decamp/model/inputs.py
        - decamp/model/layers.py
        - decamp/model/pretrain.py
        - decamp/model/shapes.py
        - decamp/params.py
        - decamp/train/__init__.py
        - decamp/train/checkpoint.py
        - decamp/train/loop.py
        - decamp/train/schedule.py
        - decamp/train/tasks.py
        - stages/train.py
      params:
        - model
        # every finetune key but the transfer recipe (decamp.params.TRANSFER_ONLY_KEYS),
        # which a random encoder ignores: changing it re-runs the pre-trained twin only
        - finetune.epochs
        - finetune.batch_size
        - finetune.batch_scope
        - finetune.lr
        - finetune.weight_decay
        - finetune.warmup_epochs
        - finetune.min_lr_ratio
        - finetune.grad_clip
        - finetune.num_workers
        - finetune.pin_memory
        - finetune.prefetch
        - finetune.precision
        - finetune.seed
        - finetune.val_every
        - finetune.log_every
        - finetune.threads
        - finetune.compile
        - finetune.collective_timeout_s
        - finetune.task
        - finetune.modes
        - finetune.label_fraction
        - finetune.huber_delta
        - finetune.winner
        - finetune.winner_agents
        - finetune.regress_agents
        - finetune.relaxed_wta
        - finetune.offsets_from
        - finetune.score_input
        - finetune.score_target
        - finetune.world_prior
        - finetune.score_norm
        - finetune.score_calibration
        - finetune.calibration_scenes
        - eval.batch_size
      outs:
        - models/s${item}/finetune-scratch.pt
        - checkpoints/s${item}/finetune-scratch:
            persist: true
        - dvclive/s${item}/finetune-scratch/plots:
            cache: false
        - metrics/seeds/s${item}/finetune-scratch.json:
            cache: false

  evaluate:
    foreach: ${seeds}
    do:
      cmd: >-
        decamp evaluate --scenes data/s${item}/scenes/val
        --model pretrained=models/s${item}/finetune-pretrained.pt
        --model scratch=models/s${item}/finetune-scratch.pt
        --live pretrained=dvclive/s${item}/finetune-pretrained
        --live scratch=dvclive/s${item}/finetune-scratch
        --metrics metrics/seeds/s${item}/eval.json --detail metrics/seeds/s${item}/eval_detail.json
        --per-scene metrics/seeds/s${item}/eval_scenes.parquet --figures plots/s${item}/eval
      deps:
        - data/s${item}/scenes/val
        - models/s${item}/finetune-pretrained.pt
        - models/s${item}/finetune-scratch.pt
        - dvclive/s${item}/finetune-pretrained/plots
        - dvclive/s${item}/finetune-scratch/plots
        - decamp/__init__.py
        - decamp/atomic.py
        - decamp/choices.py
        - decamp/cli.py
        - decamp/constants.py
        - decamp/data/__init__.py
        - decamp/data/batch.py
        - decamp/data/checksums.py
        - decamp/data/dataset.py
        - decamp/data/masking.py
        - decamp/data/store.py
        - decamp/distributed.py
        - decamp/eval/__init__.py
        - decamp/eval/baselines.py
        - decamp/eval/metrics.py
        - decamp/eval/probabilities.py
        - decamp/eval/report.py
        - decamp/eval/run.py
        - decamp/eval/submission.py
        - decamp/eval/summary.py
        - decamp/geometry.py
        - decamp/model/__init__.py
        - decamp/model/embedders.py
        - decamp/model/encoder.py
        - decamp/model/forecast.py
        - decamp/model/health.py
        - decamp/model/inputs.py
        - decamp/model/layers.py
        - decamp/model/pretrain.py
        - decamp/params.py
        - decamp/train/__init__.py
        - decamp/train/checkpoint.py
        - decamp/viz.py
      params:
        - eval
        - finetune.modes
        - finetune.task
      outs:
        - metrics/seeds/s${item}/eval_scenes.parquet
        - metrics/seeds/s${item}/eval.json:
            cache: false
        - metrics/seeds/s${item}/eval_detail.json:
            cache: false
        - plots/s${item}/eval:
            cache: false

  summarize:
    cmd: decamp summarize --root metrics/seeds --out metrics
    deps:
      - metrics/seeds   # every seed's pretrain / finetune / eval files
      - decamp/__init__.py
      - decamp/atomic.py
      - decamp/choices.py
      - decamp/cli.py
      - decamp/constants.py
      - decamp/eval/__init__.py
      - decamp/eval/summary.py
      - decamp/params.py
    params:
      - seeds
    outs:
      - metrics/eval_detail.json:
          cache: false
    metrics:
      - metrics/eval.json:
          cache: false
      - metrics/pretrain.json:
          cache: false

  viz-reconstruction:
    cmd: >-
      decamp viz reconstruction --model models/s${seeds[0]}/pretrain.pt
      --scenes data/s${seeds[0]}/scenes/val --out plots/reconstruction.png
    deps:
      - models/s${seeds[0]}/pretrain.pt
      - data/s${seeds[0]}/scenes/val
      - decamp/__init__.py
      - decamp/atomic.py
      - decamp/choices.py
      - decamp/cli.py
      - decamp/constants.py
      - decamp/data/__init__.py
      - decamp/data/batch.py
      - decamp/data/checksums.py
      - decamp/data/dataset.py
      - decamp/data/masking.py
      - decamp/data/store.py
      - decamp/distributed.py
      - decamp/eval/__init__.py
      - decamp/eval/baselines.py
      - decamp/eval/metrics.py
      - decamp/eval/probabilities.py
      - decamp/eval/report.py
      - decamp/eval/run.py
      - decamp/eval/submission.py
      - decamp/eval/summary.py
      - decamp/geometry.py
      - decamp/model/__init__.py
      - decamp/model/embedders.py
      - decamp/model/encoder.py
      - decamp/model/forecast.py
      - decamp/model/health.py
      - decamp/model/inputs.py
      - decamp/model/layers.py
      - decamp/model/pretrain.py
      - decamp/params.py
      - decamp/train/__init__.py
      - decamp/train/checkpoint.py
      - decamp/viz.py
    params:
      - mask.history
      - mask.future
      - mask.lane
    plots:
      - plots/reconstruction.png:
          cache: false

  submit:
    cmd: >-
      decamp submit --scenes data/test/scenes --raw data/test/raw
      --model models/s${seeds[0]}/finetune-pretrained.pt --out submission/test.parquet
    deps:
      - data/test/scenes
      - data/test/raw.manifest.tsv   # the raw tree beside it: the expected tracks
      - models/s${seeds[0]}/finetune-pretrained.pt
      - decamp/__init__.py
      - decamp/atomic.py
      - decamp/choices.py
      - decamp/cli.py
      - decamp/constants.py
      - decamp/data/__init__.py
      - decamp/data/batch.py
      - decamp/data/checksums.py
      - decamp/data/dataset.py
      - decamp/data/masking.py
      - decamp/data/store.py
      - decamp/distributed.py
      - decamp/eval/__init__.py
      - decamp/eval/baselines.py
      - decamp/eval/metrics.py
      - decamp/eval/probabilities.py
      - decamp/eval/run.py
      - decamp/eval/submission.py
      - decamp/eval/summary.py
      - decamp/geometry.py
      - decamp/model/__init__.py
      - decamp/model/embedders.py
      - decamp/model/encoder.py
      - decamp/model/forecast.py
      - decamp/model/inputs.py
      - decamp/model/layers.py
      - decamp/params.py
      - decamp/train/__init__.py
      - decamp/train/checkpoint.py
    params:
      - eval.batch_size
      - eval.probabilities
    outs:
      - submission/test.parquet

plots:
  - fine-tuning, pre-trained vs scratch (val minFDE, first seed):
      template: linear
      x: step
      y:
        dvclive/s${seeds[0]}/finetune-pretrained/plots/metrics/val/min_fde.tsv: min_fde
        dvclive/s${seeds[0]}/finetune-scratch/plots/metrics/val/min_fde.tsv: min_fde
  - pre-training losses (first seed):
      template: linear
      x: step
      y:
        dvclive/s${seeds[0]}/pretrain/plots/metrics/train/loss.tsv: loss
        dvclive/s${seeds[0]}/pretrain/plots/metrics/val/loss.tsv: loss
  - pre-training representation health, encoder token std per epoch (first seed):
      template: linear
      x: step
      y:
        dvclive/s${seeds[0]}/pretrain/plots/metrics/health/token_std.tsv: token_std
  - pre-training representation health, effective rank per epoch (first seed):
      template: linear
      x: step
      y:
        dvclive/s${seeds[0]}/pretrain/plots/metrics/health/effective_rank.tsv: effective_rank
