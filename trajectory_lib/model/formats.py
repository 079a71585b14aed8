"""File names and format tags of what a training writes (checkpoint.py owns the layout; the
pca baseline, model/pca.py, writes the same two files): a module of constants, below both."""

WEIGHTS_FORMAT = "trajectory_lib.cvae/1"
PCA_FORMAT = "trajectory_lib.pca/1"  # the linear baseline's weights (model/pca.py)
CHECKPOINT = "checkpoint.safetensors"
WEIGHTS = "model.safetensors"
SIDECAR = "model.json"
