"""AutoMBPO environment server: gymnasium MuJoCo and PyBullet envs served over Zenoh."""

__version__ = "0.1.0"
