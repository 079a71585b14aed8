# Prefect deployments for trajectory_lib. Deploy from the project root:
#   prefect --no-prompt deploy --all --prefect-file deploy/prefect.yaml
# (`flow stack up` does this for you). No pull section: Prefect records the project root
# as the working directory, and the process worker runs the flow from there.
name: trajectory_lib
prefect-version: 3.9.4

build: null
push: null

deployments:
  - name: default
    description: >-
      Build the dataset from the embedded real sample (8 task categories, simplified format,
      no network). Data goes to the worker's $TRAJECTORY_DATA_ROOT (set by `flow stack up`).
    entrypoint: flows/build_dataset.py:build_dataset
    tags: [trajectory_lib, build]
    parameters: {}
    work_pool:
      name: trajectory-process
      work_queue_name: default
    concurrency_limit: 1

  - name: public-bucket
    description: >-
      The paper's setting: download the 8 task categories from Google's public Quick, Draw!
      bucket (needs internet) and cap each at 50,000 drawings.
    entrypoint: flows/build_dataset.py:build_dataset
    tags: [trajectory_lib, build]
    parameters:
      source: https://storage.googleapis.com/quickdraw_dataset/full
      format: simplified
      per_class: 50000
    work_pool:
      name: trajectory-process
      work_queue_name: default
    concurrency_limit: 1

  - name: default
    description: >-
      The main job on the embedded sample: build the dataset, train Model 64 with the catalog's
      recipe (fit) and the pca baseline, register them in MLflow and evaluate them (Table 2);
      parameter latents [16, 32, 64, 128] for the whole table.
    entrypoint: flows/pipeline.py:pipeline
    tags: [trajectory_lib, build, train]
    parameters: {}
    work_pool:
      name: trajectory-process
      work_queue_name: default
    concurrency_limit: 1

  - name: default
    description: >-
      Train the CVAE at the four latent sizes on the published dataset with the catalog's recipe
      (fit) and the pca baseline, and register each as a version of its family (cvae-latent{k}-fit,
      pca-latent{k}; parameter recipes, e.g. [paper]); the champion alias moves by the promotion
      rule (trajectory_lib/model/promotion.py).
    entrypoint: flows/train.py:train
    tags: [trajectory_lib, train]
    parameters: {}
    work_pool:
      name: trajectory-process
      work_queue_name: default
    concurrency_limit: 1

  - name: scheduled
    description: >-
      Nightly: for every model family whose champion was trained on an older dataset version,
      train a challenger and promote it only if its mean path accuracy (ISO 9283) on the published
      dataset's validation command paths is better. An unchanged dataset trains nothing and says so.
      One run at a time: a trigger while one runs waits (state AwaitingConcurrencySlot, shown in
      the UI and `prefect flow-run ls`) and starts when it ends.
    entrypoint: flows/train.py:retrain
    tags: [trajectory_lib, train, scheduled]
    parameters: {}
    schedules:
      - cron: "0 3 * * *"
        timezone: UTC
        active: true
    work_pool:
      name: trajectory-process
      work_queue_name: default
    concurrency_limit:
      limit: 1
      collision_strategy: ENQUEUE   # a second trigger waits; CANCEL_NEW would skip it

  - name: default
    description: >-
      ISO 9283 evaluation of the champion of every trained model family on the published
      dataset's test command paths: Parquet tables (the paper's Table 2 and more) under
      07_model_output/metrics, figures under 08_reporting/figures, metrics on each MLflow run.
    entrypoint: flows/evaluate.py:evaluate
    tags: [trajectory_lib, evaluate]
    parameters: {}
    work_pool:
      name: trajectory-process
      work_queue_name: default
    concurrency_limit: 1

  - name: default
    description: >-
      Generate 16 drawings of a task (parameter `task`, default apple) with cvae-latent64-fit@champion,
      repair them, check each in pybullet, time the feasible ones under the Panda's limits and write
      a ROS 2 bag (MCAP) with the URDF and a JSON sidecar; the feasibility summary table is updated.
    entrypoint: flows/generate.py:generate
    tags: [trajectory_lib, generate]
    parameters: {}
    work_pool:
      name: trajectory-process
      work_queue_name: default
    concurrency_limit: 1

  - name: default
    description: >-
      Feasibility study of cvae-latent64-fit@champion: 8 drawings of every task from test
      posteriors, the prior and the fitted aggregate posterior, as decoded and after repair, at a
      rigid (2 mm) and a compliant (8 mm) pen; rates into metrics/feasibility.parquet, a grid
      figure per source and a ROS 2 bag of the feasible drawings.
    entrypoint: flows/generate.py:feasibility
    tags: [trajectory_lib, generate]
    parameters: {}
    work_pool:
      name: trajectory-process
      work_queue_name: default
    concurrency_limit: 1
