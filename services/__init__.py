"""daslam: Deep Active SLAM with reinforcement learning, as simulator, SLAM and agent processes over Zenoh."""

__version__ = "0.1.0"
