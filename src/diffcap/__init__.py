"""DiffCap: diffusion-based real-time human motion capture from six IMUs and a monocular camera."""

__version__ = "0.1.0"
