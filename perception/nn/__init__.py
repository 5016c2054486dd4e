"""The learned detector's network (docs/PERCEPTION_CONTRACTS.md "Network API"): a sparse
3D UNet (sparse.py, unet.py), PolicyNet with its semantic, offset and ScoreNet heads
(model.py), the PointGroup losses (losses.py) and training (train.py)."""

from perception.nn.model import NetPrediction, PolicyNet, load_checkpoint

__all__ = ["NetPrediction", "PolicyNet", "load_checkpoint"]
