"""The safety layer: constraint model, QP projection, TensorDict module and transform."""
from safe_torchrl.safety.projection import Projection, project

__all__ = ["Projection", "project"]
