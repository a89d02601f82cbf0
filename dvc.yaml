# The decamp pipeline. Each stage is one `decamp <command>`; training stages go through
# stages/train.py (torchrun with one process per GPU, a plain process without GPUs).
# Param keys are listed exactly, so an experiment re-runs only what it touches.
vars:
  - splits: [train, val, test]

stages:
  download:
    foreach: ${splits}
    do:
      cmd: decamp download --split ${item} --no-progress
      deps:
        - decamp/data/download.py
        - decamp/data/synthetic.py
      params:
        - data.source
        - data.path
        - data.limit
        - data.seed
        - data.synthetic.${item}
        - data.bucket
        - data.endpoint
      outs:
        - data/raw/${item}:
            persist: true   # the av2 source resumes an interrupted download

  transform:
    foreach: ${splits}
    do:
      cmd: decamp transform --split ${item} --no-progress
      deps:
        - data/raw/${item}
        - decamp/data/av2io.py
        - decamp/data/transform.py
        - decamp/data/store.py
      params:
        - transform.radius
        - transform.lane_points
        - transform.drop_offroad
        - transform.offroad_distance
        - transform.chunk_scenes
        - transform.shard_chunks
      outs:
        - data/scenes/${item}

  mask:
    cmd: decamp mask
    deps:
      - data/scenes/train
      - decamp/data/masking.py
    params:
      - mask
    outs:
      - data/masks/train

  pretrain:
    cmd: python stages/train.py pretrain --no-progress
    deps:
      - data/scenes/train
      - data/scenes/val
      - data/masks/train
      - decamp/model
      - decamp/train
      - decamp/data/dataset.py
    params:
      - model
      - pretrain
      - mask
    outs:
      - models/pretrain.pt
      - checkpoints/pretrain:
          persist: true     # resume after a crash; a finished or changed run starts fresh
          cache: false
      - dvclive/pretrain/plots:
          cache: false
    metrics:
      - metrics/pretrain.json:
          cache: false

  viz-reconstruction:
    cmd: decamp viz reconstruction --model models/pretrain.pt --scenes data/scenes/val --out plots/reconstruction.png
    deps:
      - models/pretrain.pt
      - data/scenes/val
      - decamp/viz.py
    params:
      - mask
    plots:
      - plots/reconstruction.png:
          cache: false

  finetune-pretrained:
    cmd: python stages/train.py finetune --init pretrained --no-progress
    deps:
      - models/pretrain.pt
      - data/scenes/train
      - data/scenes/val
      - decamp/model
      - decamp/train
      - decamp/data/dataset.py
    params:
      - model
      - finetune
    outs:
      - models/finetune-pretrained.pt
      - checkpoints/finetune-pretrained:
          persist: true
          cache: false
      - dvclive/finetune-pretrained/plots:
          cache: false
    metrics:
      - metrics/finetune-pretrained.json:
          cache: false

  finetune-scratch:
    cmd: python stages/train.py finetune --init scratch --no-progress
    deps:
      - data/scenes/train
      - data/scenes/val
      - decamp/model
      - decamp/train
      - decamp/data/dataset.py
    params:
      - model
      - finetune
    outs:
      - models/finetune-scratch.pt
      - checkpoints/finetune-scratch:
          persist: true
          cache: false
      - dvclive/finetune-scratch/plots:
          cache: false
    metrics:
      - metrics/finetune-scratch.json:
          cache: false

  evaluate:
    cmd: decamp evaluate
    deps:
      - data/scenes/val
      - models/finetune-pretrained.pt
      - models/finetune-scratch.pt
      - dvclive/finetune-pretrained/plots
      - dvclive/finetune-scratch/plots
      - decamp/eval
      - decamp/viz.py
    params:
      - eval
      - finetune.modes
    outs:
      - metrics/eval_scenes.parquet
      - metrics/eval_detail.json:
          cache: false
    metrics:
      - metrics/eval.json:
          cache: false
    plots:
      - plots/eval:
          cache: false

  submit:
    cmd: decamp submit
    deps:
      - data/scenes/test
      - data/raw/test
      - models/finetune-pretrained.pt
      - decamp/eval
    params:
      - eval.batch_size
    outs:
      - submission/test.parquet

plots:
  - fine-tuning, pre-trained vs scratch (val minFDE):
      template: linear
      x: step
      y:
        dvclive/finetune-pretrained/plots/metrics/val/min_fde.tsv: min_fde
        dvclive/finetune-scratch/plots/metrics/val/min_fde.tsv: min_fde
  - pre-training losses:
      template: linear
      x: step
      y:
        dvclive/pretrain/plots/metrics/train/loss.tsv: loss
        dvclive/pretrain/plots/metrics/val/loss.tsv: loss
  - pre-training representation health (encoder token std, per epoch):
      template: linear
      x: step
      y:
        dvclive/pretrain/plots/metrics/health/token_std.tsv: token_std
  - pre-training representation health (effective rank, per epoch):
      template: linear
      x: step
      y:
        dvclive/pretrain/plots/metrics/health/effective_rank.tsv: effective_rank
