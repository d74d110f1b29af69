"""AutoAvatar (Bai et al., ECCV 2022) in JAX: autoregressive neural fields for dynamic avatars."""

__version__ = "0.1.0"
