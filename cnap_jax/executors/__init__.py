"""The executors shipped pre-trained in `cnap_jax/executors/<name>`: the one list of them.

The validation of configs, the agent factory, pretraining, the processor's loader, the
training command's help and the curves' labels read it. It imports nothing of the package, so
that each of them can.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class ExecutorSpec:
    """One shipped executor, named by its folder under `cnap_jax/executors/` and its pretraining graph type."""

    summary: str
    """Which CNAP it makes and what it was pre-trained on, for the training command's help."""
    num_actions: int
    """The most actions of its training MDPs: `python -m cnap_jax.pretrain --graph <name>`'s default."""
    exact_actions: bool = False
    """Its graphs have exactly `num_actions` actions, so pretraining accepts no other number."""
    fixed_mdp: bool = False
    """Pre-trained on one fixed MDP (the authors' cartpole graph) instead of fresh random MDPs of its type."""
    pretrain_options: tuple[str, ...] = ()
    """Options beside `--graph <name>` with which `python -m cnap_jax.pretrain` rebuilt it."""
    paper_label: str | None = None
    """The paper's name of CNAP with it (CNAP-R, CNAP-B); None: not one of the paper's, labelled `CNAP (<name>)`."""


SHIPPED_EXECUTORS: dict[str, ExecutorSpec] = {
    "erdos_renyi": ExecutorSpec("CNAP-R", num_actions=8, paper_label="CNAP-R"),
    "binary": ExecutorSpec("CNAP-B, our 20-state line", num_actions=2, exact_actions=True, paper_label="CNAP-B"),
    "cartpole_tree": ExecutorSpec(
        "CNAP-B, the authors' depth-10 binary tree",
        num_actions=2,
        exact_actions=True,
        fixed_mdp=True,
        pretrain_options=("--graphs-per-batch", "1"),
    ),
}
"""Every shipped executor by name, in the order the help and error messages list them."""


def pretrain_command(name: str) -> str:
    """The `python -m cnap_jax.pretrain` command that rebuilds shipped executor `name`."""
    return " ".join(("python -m cnap_jax.pretrain --graph", name) + SHIPPED_EXECUTORS[name].pretrain_options)
