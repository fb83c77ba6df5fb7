"""Copyable examples that train flockenv with other RL libraries (RLlib, ...)."""
