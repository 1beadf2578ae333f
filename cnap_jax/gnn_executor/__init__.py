"""The GNN executor: the processor that imitates value iteration, its storage on disk, its random MDP graphs, and value iteration itself.

The executors it ships, pre-trained, are data in `cnap_jax/executors/`.
"""
