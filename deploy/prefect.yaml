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
