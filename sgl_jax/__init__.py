"""sgl_jax: SGL (Structure Guidance Learning for Camera Localization) in JAX/Flax."""

__version__ = "0.1.0"
