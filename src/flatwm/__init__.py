"""flatwm: sharpness-aware world-model training for model-based reinforcement learning."""

__version__ = "0.1.0"
