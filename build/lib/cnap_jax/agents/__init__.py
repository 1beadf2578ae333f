"""Agents: the PPO Baseline and CNAP networks, their samplers, action distributions and bins."""
