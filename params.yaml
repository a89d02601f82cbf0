# Every tunable of the pipeline. These are the defaults of every `decamp` command and of
# `dvc repro`; override one with `-S key=value` (decamp) or `dvc exp run -S key=value`.
# The defaults are CPU-sized so the embedded synthetic run finishes in minutes on 2 cores.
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
    val: 500                 # 500 val scenes: the gain's paired bootstrap SE is ~0.9 % (1.35 % at 200)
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
  # before decoding) is a `too_large` reject. AV2's format is 110 steps x tracks; the real
  # sample has 2,434 rows (58 tracks), 336 KB in its 12 read columns, a 100 KB map.
  max_track_rows: 220000     # 110 steps x 2,000 tracks: ~90x the sample
  max_track_bytes: 67108864  # 64 MiB decoded: 2x what 220,000 rows of the sample's ~138 B take
  max_map_bytes: 8388608     # 8 MiB: ~84x the sample's map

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
  linear_init: xavier        # xavier (MAE, Forecast-MAE) | trunc_normal (std 0.02: the agent tokens collapse in pre-training)
  anchor_scale: 1.0          # m per unit of the anchor PE's (x, y) input; 1 = raw metres (Forecast-MAE)

pretrain:
  epochs: 3                  # paper: 100 (`make pool-3k-150`, the larger budget: 4 at batch 16)
  batch_size: 32             # paper: 32 (global: split across DDP ranks); 279 steps here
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
  val_every: 3               # epochs between validations (the last epoch always validates; here only it)
  log_every: 1               # steps between reads of the losses off the device (a GPU sync)
  threads: 2                 # torch threads per node, split over its ranks: fixed, so the bits repeat
  alpha: 2.0                 # paper: 2.0  (weight of the alignment loss)
  # L_a (Table IV switches). paper: true. The literal MSE against the raw siamese target
  # collapses the encoder (token std 0.16-0.22x its init value); with target_norm: instance
  # it stays healthy (docs/findings.md).
  alignment: true
  spatial: true              # L_s
  motion: true               # L_m
  target: siamese            # siamese (paper) | ema: where the alignment target E_m comes from
  ema_momentum: 0.996        # ema: momentum at step 0, rising to 1 (BYOL, I-JEPA)
  target_norm: instance      # paper: none | layer (I-JEPA) | instance (data2vec): E_m before the MSE
  min_target_std: 0.05       # stop when an epoch's raw E_m per-feature std falls below (collapse)
  vc_weight: 0.0             # paper: 0 | weight of a VICReg variance-covariance term on the encoder tokens
  output_scale: 1.0          # paper: 1 | m (m/s) per unit of the reconstruction heads' output

finetune:
  task: multi_world          # multi_world (paper Table I) | single_agent (focal track, Table II)
  epochs: 40                 # paper: 60 (Forecast-MAE fine-tuning); 300 labelled scenes here
  batch_size: 32             # paper: 32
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
  modes: 6                   # paper: 6  (K worlds)
  label_fraction: 0.1        # paper: 1.0; label-scarce here: 10 % (300) of the train scenes are labelled
  huber_delta: 1.0
  winner: ade                # paper: fde (eq. 16) | ade (Forecast-MAE multi-agent)
  winner_agents: all         # all | scored: whose error picks the winner world k*
  regress_agents: all        # all | scored: whose future is regressed
  relaxed_wta: 0.0           # paper: 0 (pure WTA); share of the regression on every world
  offsets_from: constant_velocity  # paper: anchor | constant_velocity: offsets around a CV prior
  output_frame: ego          # ego | agent: offsets in ego axes or in each agent's heading frame
  score_input: scene         # scene (pooled scene token + mode) | world (+ the world's agents)
  score_target: winner       # paper: winner (the regression's k*) | metric (AV2's: least FDE over scored agents)
  world_prior: false         # paper: false | a learnable log-prior per world added to its score
  score_norm: none           # paper: none | batch: the score head's scene context standardised over the batch
  mode_init_std: 0.02        # std of the mode embeddings at init (larger: worlds start apart)
  encoder_lr_scale: 0.3      # paper: 1 | a pre-trained encoder's lr relative to lr (scratch: always 1)
  freeze_encoder_epochs: 0   # epochs a pre-trained encoder stays frozen first (LP-FT); 0 = never
  layer_decay: 1.0           # layer-wise lr decay in a pre-trained encoder (1 = off)
  output_scale: 1.0          # paper: 1 | m per unit of the generator's offsets

eval:
  miss_threshold: 2.0        # m (AV2: 2.0)
  batch_size: 64
  figure_scenes: 4
  threads: 2                 # torch threads of evaluate, submit and the figures
