"""egophi.learn: the EgoPHI network (PyTorch): training, prediction and evaluation."""

__version__ = "0.1.0"
