# Every dataset the pipeline reads or writes, named once.
# Paths are templates relative to the data root; code resolves them with
# trajectory_lib.catalog.Catalog.path(name, **fields) and never builds a path by hand.
# Data root: --data-root DIR > $TRAJECTORY_DATA_ROOT > `data_root` below (relative to this file).
# Layers follow the Kedro convention (01_raw ... 08_reporting).

data_root: data

datasets:
  raw_ndjson:
    layer: 01_raw
    path: 01_raw/quickdraw/{format}/{category}.ndjson
    format: ndjson
    description: Quick, Draw! file for one category, byte-for-byte as downloaded.
  quarantine:
    layer: 02_intermediate
    path: 02_intermediate/quarantine/{format}/{category}.jsonl
    format: jsonl
    description: Records not accepted (bad or duplicate), with source file, line number, reason and original line.
  drawings:
    layer: 02_intermediate
    path: 02_intermediate/drawings/{format}/{category}.ndjson
    format: ndjson
    description: Accepted, de-duplicated, capped drawings in the simplified frame (raw normalised + RDP).
  ingest_stats:
    layer: 02_intermediate
    path: 02_intermediate/ingest_stats/{format}/{category}.json
    format: json
    description: Per-category ingestion counts (lines, accepted, quarantined, duplicates, capped, reasons).
  waypoints:
    layer: 03_primary
    path: 03_primary/waypoints/{format}/{category}.npz
    format: npz
    description: Canvas waypoints in the world frame (metres), pen state and stroke index; schema in trajectory_lib/sketches/canvas.py.
  trajectories:
    layer: 04_feature
    path: 04_feature/trajectories/{format}/{category}/batch-{batch:04d}.npz
    format: npz
    description: Planned and validated 512-step joint trajectories per batch; schema in trajectory_lib/dataset/trajectory_io.py.
  hdf5_shards:
    layer: 05_model_input
    path: 05_model_input/shards/{format}/shard-{index:05d}.h5
    format: hdf5
    description: Training shards; schema in trajectory_lib/dataset/shards.py.
  shard_manifest:
    layer: 05_model_input
    path: 05_model_input/shards/{format}/manifest.json
    format: json
    description: Shard list, counts per class and split, sha256 per shard, dataset version.
  training_cache:
    layer: 05_model_input
    path: 05_model_input/training_cache/{dataset_version}
    format: npy
    description: Uncompressed, memory-mapped copy of a split's joints for streaming training, one folder per dataset version (disposable, rebuilt from the shards); schema in trajectory_lib/model/data.py.
  model_dir:
    layer: 06_models
    path: 06_models/{dataset_version}/cvae_{recipe}_latent{latent}_{run_key}
    format: safetensors
    description: One training of the CVAE on one dataset version; model.safetensors (best epoch) + model.json, checkpoint.safetensors (resume point); schema in trajectory_lib/model/checkpoint.py.
  model_registry:
    layer: 06_models
    path: 06_models/mlflow.db
    format: mlflow-sqlite
    description: MLflow tracking store and model registry (runs, versions, the champion alias); $MLFLOW_TRACKING_URI overrides it.
  mlflow_artifacts:
    layer: 06_models
    path: 06_models/mlflow-artifacts
    format: mlflow-artifacts
    description: Artifacts of the MLflow runs logged to the default store (weights, config, loss curve).
  recogniser:
    layer: 06_models
    path: 06_models/{dataset_version}/recogniser_{settings_key}
    format: safetensors
    description: The scorer of generated drawings (a small CNN on pen-down rasters), trained on the dataset version's train split; weights, sidecar and its rasters; schema in trajectory_lib/evaluation/recogniser.py.
  latent_prior:
    layer: 06_models
    path: 06_models/{dataset_version}/latent_prior_{run_id}_{settings_key}
    format: safetensors
    description: A latent diffusion prior fitted to one trained CVAE's train codes (the source `diffusion` of generation); schema in trajectory_lib/model/latent_prior.py.
  metric_tables:
    layer: 07_model_output
    path: 07_model_output/metrics/{table}.parquet
    format: parquet
    description: ISO 9283 accuracy / repeatability tables (paper Table 2) for analysts; schemas in trajectory_lib/metrics/tables.py.
  evaluation_parts:
    layer: 07_model_output
    path: 07_model_output/evaluation/{dataset_version}/{run_id}_{settings_key}
    format: parquet
    description: One model's evaluation (its rows of the tables, figure data, optional samples); layout in trajectory_lib/evaluation/run.py.
  generation_run:
    layer: 07_model_output
    path: 07_model_output/generation/{model}/{task}_{source}_seed{seed}
    format: rosbag2-mcap
    description: "One `flow run generate`: ROS 2 bag, URDF, JSON sidecar, per-drawing feasibility, figure; layout in trajectory_lib/generation/outputs.py."
  feasibility_study:
    layer: 07_model_output
    path: 07_model_output/feasibility/{model}_seed{seed}
    format: rosbag2-mcap
    description: "One feasibility study (`flow run generate --all-tasks`, the main job's last step): bag of the feasible drawings, URDF, study.json, drawings.parquet, a grid figure per source; layout in trajectory_lib/generation/study.py."
  ros_export:
    layer: 07_model_output
    path: 07_model_output/ros_export/{dataset_version}_{split}
    format: rosbag2-mcap
    description: Dataset trajectories of one split as a ROS 2 bag (+ URDF, export.json); trajectory_lib/generation/run.py.
  build_report:
    layer: 08_reporting
    path: 08_reporting/build_report_{format}.json
    format: json
    description: Per-category counts of the build-dataset flow; counts reconcile (see README).
  figures:
    layer: 08_reporting
    path: 08_reporting/figures/{name}.png
    format: png
    description: Plots for people (build summary, metric tables).
  task_results:
    layer: 09_orchestration
    path: 09_orchestration/prefect_results
    format: prefect-results
    description: Persisted Prefect task results and cache records (delete with the data root).

# Default run configuration; the CLI and flow parameters override it.
run:
  ingest:
    format: simplified            # simplified | raw
    categories: [apple, ant, cactus, candle, crab, duck, face, pig]  # the 8 tasks (label = index)
    per_class: 50000              # paper: 50,000 drawings per task; deterministic by key_id hash
    max_line_bytes: 1000000       # longer lines are quarantined as line_too_long
    rdp_epsilon: 2.0              # raw -> simplified frame (SPEC 1)
    augment: 0                    # K similarity-transformed copies per drawing, each planned + validated (--augment K)
    augment_rotation_deg: 10.0    # copy rotation uniform in [-r, r] degrees about the canvas centre
    augment_scale: [0.75, 1.0]    # copy scale uniform in [low, high] (then a shift inside the margin)
    augment_stretch: 0.0          # > 0: each copy's canvas axes also scaled apart, uniform in [1-a, 1+a]
  split:
    train: 0.8
    val: 0.1
    test: 0.1
  canvas:
    center_xyz: [0.50, 0.0, 0.005]  # drawing-surface centre in the world (= robot base) frame, m
    yaw: 0.0                        # rotation of the canvas about world z, rad
    size: 0.30                      # square side, m
    thickness: 0.005                # board on the table top (z = 0)
    margin: 0.02                    # kept free on every side, m
  pen:
    tip_offset: 0.20                # pen tip beyond the flange, m (SPEC 2)
    lift_height: 0.03               # pen-up height above the surface, m (SPEC 3.1)
    max_spacing: 0.003              # pen-down densification, m (SPEC 3.1)
  scene:
    obstacles: []                   # e.g. [{center: [0.5, 0.0, 0.1], size: [0.05, 0.6, 0.2], yaw: 0.0}]
    pen_up_clearance: 0.005         # m, pen-up tip above the canvas (validator, SPEC 4)
    planner_padding: 0.01           # m, extra margin of the planner's sphere model
  planning:
    planner: RRTConnect             # any ompl.geometric planner class name
    time_budget: 1.0                # s per OMPL query
    resolution: 0.02                # rad, collision checking along joint paths
    force_ompl: false               # true: OMPL for every transit (no straight segments)
    # resampling weight of a transit's joint-space length (rad) against strokes (m): the tip moves
    # ~0.30 m per joint radian in a transit, so 0.30 gives one tip speed per step in the air and on
    # the paper (0.05, the first datasets: transits got ~6x fewer steps per tip metre, and 91 % of
    # a model's worst tip errors fell on them; docs/experiments.md)
    transit_metres_per_rad: 0.30
    # m above the surface: with a number (e.g. 0.006) the pen's descent onto a stroke and rise off
    # it get steps by length like the strokes, down to that floor; null: the whole 30 mm lift in
    # one step. 0.006 gained 0.10-0.13 cm on quickdraw-large (docs/experiments.md, point 15); null
    # until the main job's figures are measured again with it
    vertical_floor: null
  validation:
    max_tip_error: 0.001            # m, pen-down tip to the commanded stroke
    max_joint_step: 0.25            # rad per joint between consecutive steps
    collision_check: certified      # certified (every state + the motion between, faster) | exhaustive (each of the 512 states)
  execution:
    batch_size: 128                 # drawings per planning task
    piece_size: 32                  # the build's last batches are cut into pieces of this size over the pool
    workers: 2                      # processes for planning tasks
    dask_address: null              # tcp://host:8786 to run planning on an existing Dask cluster
  shards:
    shard_size: 1024                # trajectories per HDF5 shard

# CVAE training (SPEC 6; trajectory_lib/model/config.py documents every field and the choices
# the paper leaves open). `flow train` / the train tasks read this section; CLI options override.
# The sections below are the paper's recipe; a recipe overrides some of their keys and names a
# model family (cvae-latent64 for paper, cvae-latent64-<recipe> otherwise). docs/experiments.md
# gives the measurements behind the default.
train:
  recipe: fit                       # what `flow run train` / `pipeline` trains unless --recipe says
  recipes:                          # paper and task-space are built in (paper: the sections as written)
    fit:                            # learns the command (docs/experiments.md): dataset-standardised joints,
      # a linear head, KL weight 0.1 with warm-up and free bits, a smooth-max pen-tip error term,
      # and a learned per-task prior p(z | y), so that drawings sampled from the prior are feasible
      loss: {kl_weight: 0.1, kl_warmup_steps: 1000, free_bits: 0.05, tip_weight: 5000.0, tip_temperature: 0.005}
      # and the denoising criterion: a quarter of the encoder's inputs noisy (Gaussian or uniform,
      # level log-uniform in [3e-3, 0.02]), the target clean: under the paper's Gaussian noise 45.9 ->
      # 10.0 cm on val (docs/experiments.md points 17 and 27); the encoder and the decoder read
      # the command's noise level (noise_level), so one decoder draws noisy codes blurred and clean
      # ones sharply (point 25); 4,000 steps, the cosine run to its end, with fused AdamW and in
      # bfloat16 where the hardware has it natively (precision: auto; float32 elsewhere): in the time of
      # 3,000 float32 steps, Table 2 3.86 -> 3.56, Gaussian 10.23 -> 9.98 (point 26)
      model: {normalization: dataset, residual: none, output: linear, prior: learned,
              encoder_noise_level: true, decoder_noise_level: true}
      loop: {optimizer: adamw, learning_rate: 0.002, weight_decay: 0.0001, lr_schedule: warmup_cosine,
             warmup_steps: 100, max_steps: 4000, grad_clip: 100.0, monitor: val_tip_max,
             patience: 1000000, input_noise: 0.25, input_noise_min: 0.003, input_noise_max: 0.02,
             precision: auto, fused_optimizer: true}
      # at 128 the linear code is strong: the CVAE starts as pca-latent128 and learns what it
      # misses (3.09 vs fit's 3.69 and pca's 3.26 cm; at 16-64 it does not help: docs/experiments.md)
      by_latent: {128: {model: {residual: pca}}}
  model:
    latent: 64                      # k, one of 16, 32, 64, 128 (the paper's Models 16..128)
    channels: [32, 64, 128, 256]    # encoder Conv1d widths (stride 2 each: 512 -> 32 steps); decoder mirrors
    kernel: 4                       # conv / transposed-conv kernel, steps (2 x stride: no checkerboard)
    stride: 2                       # each layer halves (encoder) / doubles (decoder) the length
    hidden: 0                       # extra dense + ReLU layer width before the heads / after [z, y]; 0 = none
    n_joints: 7                     # Panda joints (channels of x)
    n_steps: 512                    # N_max; divisible by stride ** len(channels)
    n_tasks: null                   # one-hot size; null = the dataset's task count
  loss:
    kind: paper                     # paper: MAE (eq. 1) + KL (eq. 2) | task-space: plus mean pen-tip distance
    kl_weight: 1.0                  # weight of the KL term (eq. 3: 1)
    task_space_weight: 1000.0       # per metre of mean pen-tip distance (task-space kind only)
    # reduction: MAE summed over the 512 x 7 elements and KL summed over the latent, both averaged over the batch
  loop:
    epochs: 200                     # at most; early stopping usually ends sooner
    batch_size: 64
    learning_rate: 0.001            # RMSprop
    rmsprop_alpha: 0.9              # squared-gradient smoothing (Keras rho)
    rmsprop_eps: 1.0e-7             # Keras' default
    patience: 8                     # epochs without a better validation loss before stopping
    min_delta: 0.0                  # an improvement must beat the best validation loss by more than this
    seed: 0                         # init, batch order and noise are functions of it (resume is bit-equal on CPU)
    threads: 2                      # torch.set_num_threads
    train_split: train
    val_split: val                  # early stopping watches this split
    device: auto                    # auto (CUDA when available) | cpu | cuda
    preload: auto                   # true: load the splits into memory; false: stream; auto: preload <= 1 GiB
    stream_copy: true               # streaming reads an uncompressed copy (training_cache), not the LZF shards
    block_rows: 8                   # contiguous shard rows per h5py slice read
    progress: true                  # rich progress bar on stderr

# ISO 9283 evaluation (SPEC 7; trajectory_lib/evaluation/config.py documents every field).
# `flow run evaluate` reads this section; CLI options override.
evaluate:
  commands_per_task: 10             # command paths per task (paper: 10), chosen by key_id hash
  pose_samples: 30                  # posterior samples per command for pose characteristics (paper: 30)
  path_samples: 10                  # attained paths per command for path characteristics (paper: 10)
  split: test                       # where the command paths come from
  compare_split: train              # the same summary on this split (fitting vs generalisation); null = off
  conditions: [clean, gaussian, uniform]  # input noise studies on the normalised command (paper)
  gaussian_variance: 0.01           # N(0, 0.01): sigma 0.1 (paper)
  uniform_peak: 0.01                # U(-0.01, 0.01) (paper)
  geometric_window: 32              # steps searched for a plane crossing (ISO 9283 geometric pairing)
  interpolation_steps: 8            # alphas of the latent interpolation figure
  batch_size: 64                    # trajectories per decode batch (64 measured fastest on 2 cores)
  seed: 0                           # posterior noise; the same for every model (paired comparison)
  # each CVAE also scored as "<family>+refined": its posterior means refined per command by this
  # many Adam steps on the command's own training loss (trajectory_lib/model/inference.py); 0: off
  refine_steps: 100
  refine_learning_rate: 0.05        # Adam's step on the codes, latent units
  # the noise sweep (beyond the paper): both noise kinds at these levels (variance, peak) on the
  # main split, path characteristics only: table noise_sweep, figure eval_noise_sweep; []: off
  noise_sweep: [0.0001, 0.001, 0.003, 0.01]

# Generation for a robot (SPEC 8; trajectory_lib/generation/config.py). `flow run generate` reads it.
generate:
  n: 16                             # drawings per run
  seed: 0
  # where `flow run generate --prior` draws its codes: parzen (a Parzen window on the model's train
  # codes, each task's width its code spacing: the prior that draws its task, docs/experiments.md
  # points 18 and 21), model (the recipe's own
  # p(z | y): fit's learned diagonal Gaussian, N(0, I) for the paper's) or diffusion
  prior: parzen
  # the parzen prior's bandwidth over each task's code spacing (null: model/latent_prior.py
  # PARZEN_SCALE, 1.0); 1.0 chosen on val for fit by the margin rule of docs/experiments.md point 26
  # (point 27; 1.1 for point 26's fit, 1.2 for fit with 6,000 float32 steps: point 25)
  parzen_scale: 1.0
  feasibility:                      # trajectory_lib/simulation/feasibility.py
    max_joint_step: 0.25            # rad between consecutive steps (the build's bound)
    pen_down_height: 0.002          # m: tip at most this above the surface (over the canvas) = pen down
    pen_compliance_mm: 2.0          # mm the tip may go below the surface: rigid pen 2, spring-loaded holder ~8
    penetration_tolerance: 0.0001   # m: contacts shallower than this are touching, not colliding
    max_substep: 0.05               # rad: the motion between states is checked at sub-states this close
    min_pen_down_fraction: 0.05     # fewer pen-down states than this fraction draw nothing (empty_drawing)
  repair:                           # before the check, trajectory_lib/generation/repair.py (false: off)
    enabled: true
    pen_down_below: 0.012           # m above the surface: a lower pen-up tip puts the pen down (hysteresis)
    pen_up_above: 0.018             # m: a higher pen-down tip lifts the pen (between the two the state holds)
    min_run: 2                      # steps: a shorter pen run between two of the other state is a flicker
    surface_tolerance: 0.0002       # m: pen-down tips this close to the surface stay as they are
    clearance: 0.010                # m: lower pen-up tips are lifted to this height over the canvas or table
  timing:                           # time-optimal (TOPP-RA), trajectory_lib/export/timing.py
    velocity_limits: [2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61]   # rad/s, Franka Panda datasheet
    acceleration_limits: [15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0]    # rad/s^2, Franka Panda datasheet
    scale: 0.9                      # fraction of the limits used (margin between waypoints)
  animation:                        # a GIF of the Panda drawing, trajectory_lib/export/animation.py (false: off)
    enabled: true
    per_task: 2                     # the first exported drawings of each task that get one
    frames: 20                      # frames evenly spaced in the drawing's TOPP-RA time (~70-90 ms each to render)
    width: 320                      # px
    height: 240
