"""sgl_jax: SGL (Structure Guidance Learning for Camera Localization) in JAX/Flax."""

from sgl_jax.api import Prediction, init, load, predict
from sgl_jax.model import SGLParams

__version__ = "0.1.0"
__all__ = ["Prediction", "SGLParams", "init", "load", "predict"]
