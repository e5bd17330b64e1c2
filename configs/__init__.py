"""Dataset presets, installed as the package ``sgl_jax_configs`` (``config.load_preset``)."""
