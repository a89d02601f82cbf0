# Every tunable of the pipeline. These are the defaults of every `decamp` command and of
# `dvc repro`; override one with `-S key=value` (decamp) or `dvc exp run -S key=value`.
# The defaults are sized for a CPU run on the synthetic data.
# Where the paper (DECAMP, section IV) uses another value it is given as `# paper: ...`;
# the paper preset (decamp/presets.py, README.md) switches every such key at once.
# docs/pipeline.md lists every key with what it accepts.

# The DAG runs every stage once per seed (data, masks, pre-training and fine-tuning seeds all
# set to it) and reports mean ± std over the seeds (metrics/eval.json). paper: one run.
seeds: [0, 1, 2]

data:
  source: synthetic          # synthetic | local | av2
  path: ""                   # local: an AV2 motion-forecasting root with <split>/<scenario_id>/
  limit: 0                   # 0 = every scenario; N = a deterministic subset of N per split
  seed: 0                    # synthetic scenarios are a pure function of (seed, split, index)
  synthetic:                 # scenarios per split for source=synthetic
    train: 3000              # all of it pre-trains; finetune.label_fraction of it is labelled
    val: 500                 # the scenes every metric is measured on
    test: 100
  bucket: s3://argoverse/datasets/av2/motion-forecasting
  endpoint: ""               # S3 endpoint URL; empty = AWS (or $DECAMP_S3_ENDPOINT)
  download_workers: 64

transform:
  radius: 150.0              # m around the AV at the current step (Forecast-MAE: 150)
  lane_points: 20            # centerline points per lane segment after resampling
  drop_offroad: false        # drop agents farther than offroad_distance from every lane
  offroad_distance: 5.0      # m (never drops the AV, focal or scored tracks)
  chunk_scenes: 512          # scenes per zarr chunk
  shard_chunks: 16           # chunks per shard file
  # Bounded ingest: a scenario past a cap (read from the Parquet metadata / the map's size,
  # before decoding) is a `too_large` reject.
  max_track_rows: 220000     # 110 steps x 2,000 tracks
  max_track_bytes: 67108864  # 64 MiB of decoded track columns
  max_map_bytes: 8388608     # 8 MiB map file

mask:
  history: 0.3               # paper: 0.3  (r1)
  future: 0.7                # paper: 0.7  (r2)
  lane: 0.5                  # paper: 0.5  (r3)
  views: 4                   # cached views per token; epoch e uses view e mod views
  seed: 0
  span: random               # paper: random (uniform steps) | block (one run of consecutive steps) | token (whole tokens, Forecast-MAE)

model:
  dim: 64                    # paper: 128  (D)
  heads: 4                   # paper: 8
  encoder_depth: 2           # paper: 4
  regressor_depth: 1         # paper: 2
  spatial_decoder_depth: 1   # paper: 4
  motion_decoder_depth: 1    # paper: 2
  dropout: 0.1               # paper: 0.1
  mlp_ratio: 4.0

pretrain:
  epochs: 4                  # paper: 100 (4 = mask.views: each epoch reads its own cached masks)
  batch_size: 32             # paper: 32 per GPU (2 GPUs: a global batch of 64)
  batch_scope: rank          # rank: batch_size per rank (global = x ranks) | global: shared out over the ranks
  lr: 0.003                  # paper: 3e-3
  weight_decay: 0.01         # paper: 1e-2
  warmup_epochs: 1.0         # paper: 10 (Forecast-MAE)
  min_lr_ratio: 0.01
  grad_clip: 5.0
  num_workers: 0             # loader processes per rank; batches and their order do not depend on it
  pin_memory: false          # pinned batches, non-blocking copies to the GPU (CUDA only)
  prefetch: 2                # windows each loader worker builds ahead
  precision: fp32            # fp32 | bf16 (autocast; the layers that read or write metres stay fp32)
  seed: 0
  val_every: 3               # epochs between validations (the last epoch always validates)
  log_every: 1               # steps between reads of the losses off the device (a GPU sync)
  threads: 2                 # torch threads per node, split over its ranks: fixed, so the bits repeat
  compile: false             # torch.compile the step on bucketed shapes: for GPU nodes (docs/gpu.md)
  collective_timeout_s: 300  # a collective waiting longer for the other ranks fails the run
  alpha: 2.0                 # paper: 2.0  (weight of the alignment loss)
  alignment: true            # paper: true  (L_a; the three are Table IV's switches)
  spatial: true              # paper: true  (L_s)
  motion: true               # paper: true  (L_m)
  # E_m before the alignment MSE. paper: none, which collapses the encoder (docs/findings.md)
  target_norm: instance      # none | layer (I-JEPA) | instance (data2vec)
  min_target_std: 0.05       # stop when an epoch's raw E_m per-feature std falls below (collapse)

finetune:
  task: multi_world          # multi_world (paper Table I) | single_agent (focal track, Table II)
  epochs: 40                 # paper: 60 (Forecast-MAE fine-tuning)
  batch_size: 32             # paper: 32 per GPU
  batch_scope: rank
  lr: 0.003                  # paper: 3e-3
  weight_decay: 0.01         # paper: 1e-2
  warmup_epochs: 1.0
  min_lr_ratio: 0.01
  grad_clip: 5.0
  num_workers: 0
  pin_memory: false
  prefetch: 2
  precision: fp32
  seed: 0
  val_every: 20              # epochs between validations (the last epoch always validates)
  log_every: 1
  threads: 2
  compile: false
  collective_timeout_s: 300
  modes: 6                   # paper: 6  (K worlds)
  label_fraction: 0.1        # paper: 1.0 | share of the train scenes that are labelled
  huber_delta: 1.0
  winner: ade                # paper: fde (eq. 16) | ade (Forecast-MAE multi-agent)
  winner_agents: all         # all | scored: whose error picks the winner world k*
  regress_agents: all        # all | scored: whose future is regressed
  relaxed_wta: 0.0           # paper: 0 (pure WTA); share of the regression on every world
  offsets_from: constant_velocity  # paper: anchor | constant_velocity: offsets around a CV prior
  score_input: scene         # scene (pooled scene token + mode) | world (+ the world's agents)
  score_target: winner       # paper: winner (the regression's k*) | metric (AV2's: least FDE over scored agents)
  world_prior: false         # paper: false | a learnable log-prior per world added to its score
  score_norm: none           # paper: none | batch: the score head's scene context standardised over the batch
  score_calibration: temperature_bias  # paper: none | temperature_bias: fitted on train scenes after the last epoch
  calibration_scenes: unlabelled  # unlabelled: the train scenes fine-tuning did not label (held out) | labelled
  encoder_lr_scale: 0.3      # paper: 1 | a pre-trained encoder's lr relative to lr (scratch: always 1)

eval:
  miss_threshold: 2.0        # m (AV2: 2.0)
  batch_size: 64
  figure_scenes: 4
  threads: 2                 # torch threads of evaluate, submit and the figures
  probabilities: brier       # paper: scores | brier: the least expected Brier penalty under the scores (the leaderboard's metric)
