"""pfdrl: personalized federated MADDPG for multi-UAV mobile edge computing."""

__version__ = "0.2.0"
