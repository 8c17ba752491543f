"""offripp: offline reinforcement learning for informative path planning."""

__version__ = "0.1.0"
