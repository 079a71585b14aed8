"""The conditional convolutional VAE (SPEC 6): config, model, torch FK, losses, batches from
the shards, the training loop with callbacks, safetensors checkpoints, MLflow registry.

Nothing here imports Prefect; MLflow is imported only by ``registry`` when it is used.
"""

from trajectory_lib.model.config import LossConfig, ModelConfig, TrainConfig, TrainSection
from trajectory_lib.model.cvae import CVAE, build_model

__all__ = ["CVAE", "LossConfig", "ModelConfig", "TrainConfig", "TrainSection", "build_model"]
