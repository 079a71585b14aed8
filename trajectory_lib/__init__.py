"""trajectory_lib: Quick, Draw! sketches -> Franka Panda drawing trajectories -> conditional VAE.

The plain library. It never imports Prefect; ``tasks/`` adapts it to Prefect and ``flows/``
orders the steps.
"""

__version__ = "0.1.0"
