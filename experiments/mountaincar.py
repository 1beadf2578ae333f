"""MountainCarContinuous tables of the paper (Tables 1, 2, 3, 5, 6) and the ablations of issue 25.

Paper protocol: 100 training episodes (20 rollouts of 5 parallel 999-step episodes), then
the mean reward over 100 evaluation episodes per seed; all seeds of one row train in one
jax.vmap. Training and evaluation keys are derived apart (`cnap_jax.runs.trained`), as in the
training CLI. Two commands:

  python experiments/mountaincar.py measure --seeds 50               # every row, into results/
  python experiments/mountaincar.py measure --seeds 50 --tables 1    # Table 1's rows only
  python experiments/mountaincar.py report                           # results/mountaincar.md

`measure` trains and evaluates the rows missing from `RESULTS_DIR/mountaincar_rows.json` and
adds each to it as it finishes; it needs no statistics library, so it runs on a bare GPU
machine. `report` writes `mountaincar.md` and `mountaincar_per_seed.csv` from that store,
with rliable's intervals (`cnap_jax.stats`, the `stats` extra).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import jax
import numpy as np
import tyro

from cnap_jax.config import ScriptRefusal, TrainConfig, preset, run_script
from cnap_jax.envs import make_env
from cnap_jax.failures import check_script_arguments, exit_process, write_atomically
from cnap_jax.gnn_executor.storage import ExecutorLoadError
from cnap_jax.progress import PhaseSeconds, use_compilation_cache
from cnap_jax.runs.episodes import evaluate_seeds
from cnap_jax.runs.provenance import code_version
from cnap_jax.runs.trained import eval_keys, train_keys
from cnap_jax.training.loop import jit_train_seeds, make_train
from cnap_jax.training.seeds import vmap_seeds
from cnap_jax.training.transition_warmup import PretrainedTransition

RESULTS = Path(__file__).parent / "results"

LABELS = {"ppo": "PPO Baseline", "ppo_transe": "PPO + TransE encoder", "cnap_b": "CNAP-B", "cnap_r": "CNAP-R"}


@dataclasses.dataclass(frozen=True)
class Variant:
    """One row: an agent, its two ablated hyperparameters and the ablation options."""

    agent: str
    """'ppo', 'ppo_transe' (PPO with CNAP's pre-trained encoder and TransE loss, no executor: the
    CNAP agent with `planning` 'none'), 'cnap_b' (CNAP-B) or 'cnap_r' (CNAP-R, Erdős–Rényi executor)."""
    bins: int
    """N."""
    gnn_steps: int = 1
    """d."""
    planning: str = "executor"
    """CNAP: 'executor', or 'zeroed' (the heads read [z, 0])."""
    policy_head_init: str = "orthogonal"
    """'orthogonal' (ours) or 'pytorch' (the authors')."""
    graph: str = "binary"
    """CNAP-B's executor: 'binary' (our 20-state line) or 'cartpole_tree' (the authors' tree)."""
    preset: str = "paper"
    """'paper' (ours) or 'authors' (`cnap_jax.config.authors_changes`)."""

    @property
    def label(self) -> str:
        return LABELS[self.agent]

    @property
    def changes(self) -> str:
        """What differs from the row of this agent, bins and steps with our settings; '' for none."""
        defaults = Variant(self.agent, self.bins, self.gnn_steps)
        return ", ".join(
            f"{field.name} {getattr(self, field.name)}"
            for field in dataclasses.fields(self)
            if getattr(self, field.name) != getattr(defaults, field.name)
        )

    @property
    def key(self) -> str:
        """The row's key in `mountaincar_rows.json`: agent/bins/steps, then the changes."""
        return "/".join([f"{self.agent}/{self.bins}/{self.gnn_steps}"] + [
            f"{field.name}={getattr(self, field.name)}"
            for field in dataclasses.fields(self)[3:]
            if getattr(self, field.name) != field.default
        ])

    @property
    def ppo_reference(self) -> Variant:
        """The PPO Baseline row this row is compared with: same bins, init and preset."""
        return Variant("ppo", self.bins, policy_head_init=self.policy_head_init, preset=self.preset)

    def config(self, seeds: int, eval_episodes: int, seed: int) -> TrainConfig:
        config = preset("mountaincar", self.preset)
        executor = {"cnap_b": self.graph, "cnap_r": "erdos_renyi"}.get(self.agent, config.agent.executor)
        agent = dataclasses.replace(
            config.agent,
            kind="ppo" if self.agent == "ppo" else "cnap",
            executor=executor,
            num_bins=self.bins,
            gnn_steps=self.gnn_steps,
            planning="none" if self.agent == "ppo_transe" else self.planning,
            policy_head_init=self.policy_head_init,
        )
        return dataclasses.replace(config, agent=agent, num_seeds=seeds, seed=seed, eval_episodes=eval_episodes)


# The paper's numbers: (mean, std) of the reward over 100 episodes and 10 seeds.
PAPER = {
    Variant("ppo", 5): (-2.16, 1.25), Variant("ppo", 10): (-4.96, 1.24), Variant("ppo", 15): (-3.95, 0.77),
    Variant("cnap_b", 5): (29.46, 57.57), Variant("cnap_b", 10): (55.73, 45.10), Variant("cnap_b", 15): (22.79, 41.24),
    Variant("cnap_r", 5): (20.32, 53.13), Variant("cnap_r", 10): (63.41, 37.89), Variant("cnap_r", 15): (26.21, 46.44),
    Variant("cnap_b", 10, 2): (46.93, 44.13), Variant("cnap_b", 10, 3): (40.58, 48.20),
    Variant("cnap_r", 10, 2): (34.49, 47.77), Variant("cnap_r", 10, 3): (43.61, 46.16),
    Variant("cnap_r", 50): (-8.88, 1.13), Variant("cnap_r", 100): (-13.50, 1.60),
}

# The authors' released code, run outside the project as a new user would (README arguments,
# 2-core CPU, 10 seeds, 5 test episodes per check instead of 100, three patches needed to run
# it): mean +- std over seeds of their reported "largest average reward"; no seed solved.
AUTHORS_CODE = {"ppo": (-4.44, 1.24), "cnap_r": (-4.04, 0.74), "cnap_b": (-6.06, 2.22)}

TABLES = {
    "1": ("Table 1: 10 bins, 1 GNN step", [Variant(a, 10) for a in ("ppo", "cnap_b", "cnap_r")]),
    "planning": (
        "Planning or representation? 10 bins, 1 GNN step",
        [Variant("ppo", 10), Variant("ppo_transe", 10), Variant("cnap_r", 10), Variant("cnap_r", 10, planning="zeroed"),
         Variant("cnap_b", 10), Variant("cnap_b", 10, graph="cartpole_tree")],
    ),
    "init": (
        "Policy-head init: ours (orthogonal, gain 0.01) against PyTorch's default, 10 bins",
        [Variant(a, 10, policy_head_init=init) for init in ("orthogonal", "pytorch") for a in ("ppo", "cnap_b", "cnap_r")]
        # The planning controls under PyTorch's init, where CNAP solved more seeds than PPO.
        + [Variant("ppo_transe", 10, policy_head_init="pytorch"), Variant("cnap_r", 10, planning="zeroed", policy_head_init="pytorch")],
    ),
    "2": ("Table 2: action bins", [Variant(a, n) for a in ("ppo", "cnap_b", "cnap_r") for n in (5, 10, 15)]),
    "authors": (
        "The authors' settings (`preset('mountaincar', 'authors')`), 10 bins; their CNAP-B graph",
        [Variant("ppo", 10, policy_head_init="pytorch", preset="authors"),
         Variant("cnap_b", 10, policy_head_init="pytorch", graph="cartpole_tree", preset="authors"),
         Variant("cnap_r", 10, policy_head_init="pytorch", preset="authors"),
         # The planning controls with those settings: their PPO baseline (with the TransE encoder), and the executor zeroed.
         Variant("ppo_transe", 10, policy_head_init="pytorch", preset="authors"),
         Variant("cnap_r", 10, planning="zeroed", policy_head_init="pytorch", preset="authors")],
    ),
    "3": ("Table 3: GNN steps, 10 bins", [Variant(a, 10, d) for a in ("cnap_b", "cnap_r") for d in (1, 2, 3)]),
    "5": ("Table 5: CNAP-R, many bins, 1 GNN step", [Variant("cnap_r", n) for n in (10, 50, 100)]),
    "6": ("Table 6: CNAP-R, GNN steps x bins", [Variant("cnap_r", n, d) for d in (1, 2, 3) for n in (5, 10, 15)]),
}

# Comparisons that separate planning from the encoder: (row, against, what it asks). CNAP-B with
# its executor's output zeroed is CNAP-R zeroed: the executors differ only in the frozen
# processor, which a zeroed row never runs (same parameters, same program otherwise).
PLANNING_COMPARISONS = [
    (Variant("cnap_r", 10), Variant("cnap_r", 10, planning="zeroed"), "does CNAP-R's executor output help?"),
    (Variant("cnap_b", 10), Variant("cnap_r", 10, planning="zeroed"), "does CNAP-B's executor output help?"),
    (Variant("cnap_r", 10), Variant("ppo_transe", 10), "CNAP-R against the baseline with its encoder"),
    (Variant("ppo_transe", 10), Variant("ppo", 10), "does the TransE encoder help PPO?"),
    (Variant("cnap_b", 10, graph="cartpole_tree"), Variant("cnap_b", 10), "the authors' tree against our line"),
    (Variant("cnap_r", 10, policy_head_init="pytorch"), Variant("cnap_r", 10), "PyTorch's init against ours, CNAP-R"),
    (Variant("ppo", 10, policy_head_init="pytorch"), Variant("ppo", 10), "PyTorch's init against ours, PPO"),
    (Variant("cnap_r", 10, policy_head_init="pytorch"), Variant("cnap_r", 10, planning="zeroed", policy_head_init="pytorch"),
     "does CNAP-R's executor output help under PyTorch's init?"),
    (Variant("cnap_r", 10, policy_head_init="pytorch"), Variant("ppo_transe", 10, policy_head_init="pytorch"),
     "CNAP-R against the baseline with its encoder, PyTorch's init"),
    (Variant("cnap_b", 10, policy_head_init="pytorch", graph="cartpole_tree", preset="authors"),
     Variant("ppo", 10, policy_head_init="pytorch", preset="authors"), "CNAP-B (their tree) against bare PPO, the authors' settings"),
    (Variant("cnap_b", 10, policy_head_init="pytorch", graph="cartpole_tree", preset="authors"),
     Variant("ppo_transe", 10, policy_head_init="pytorch", preset="authors"),
     "CNAP-B (their tree) against the baseline with its encoder (their PPO baseline), the authors' settings"),
    (Variant("cnap_b", 10, policy_head_init="pytorch", graph="cartpole_tree", preset="authors"),
     Variant("cnap_r", 10, planning="zeroed", policy_head_init="pytorch", preset="authors"),
     "does CNAP-B's executor output help, the authors' settings?"),
    (Variant("cnap_r", 10, policy_head_init="pytorch", preset="authors"),
     Variant("ppo_transe", 10, policy_head_init="pytorch", preset="authors"),
     "CNAP-R against the baseline with its encoder, the authors' settings"),
    (Variant("cnap_r", 10, policy_head_init="pytorch", preset="authors"),
     Variant("cnap_r", 10, planning="zeroed", policy_head_init="pytorch", preset="authors"),
     "does CNAP-R's executor output help, the authors' settings?"),
]


@dataclasses.dataclass(frozen=True)
class Settings:
    """What every row of one store shares; a store holds rows of one setting only."""

    seeds: int = 50
    """Training seeds per row (all in one jax.vmap)."""
    eval_episodes: int = 100
    """Evaluation episodes per seed."""
    seed: int = 0
    """Base seed."""


@dataclasses.dataclass(frozen=True)
class Measure(Settings):
    """Train and evaluate the rows missing from the store, adding each as it finishes."""

    tables: tuple[Literal["1", "planning", "init", "2", "authors", "3", "5", "6"], ...] = ("1", "planning", "init", "2", "authors", "3", "5", "6")
    """Tables whose rows to measure, in this order (1, planning, init, 2, authors, 3, 5, 6)."""
    max_tree_leaves: int | None = None
    """Skip CNAP variants whose expand-all tree has more leaves (bins^steps) than this; None runs all."""
    results_dir: Path = RESULTS
    """Folder of `mountaincar_rows.json` (rows measured so far, continued)."""
    compilation_cache: Path | None = Path(__file__).parent / "runs" / "jax_cache"
    """JAX's persistent compilation cache (unless JAX_COMPILATION_CACHE_DIR names one): CNAP-B's and CNAP-R's rows share their training program, and a rerun reads every program back; None: off."""


@dataclasses.dataclass(frozen=True)
class Report:
    """Write `mountaincar.md` and `mountaincar_per_seed.csv` from the store, with intervals."""

    results_dir: Path = RESULTS
    """Folder of `mountaincar_rows.json`, which receives the report."""


@dataclasses.dataclass(frozen=True)
class Row:
    """One variant's measured result, as stored in `mountaincar_rows.json`."""

    mean: float
    """Mean evaluation return over all episodes of all seeds."""
    std: float
    """Its std over all episodes of all seeds."""
    seed_means: list[float]
    """Per seed, the mean evaluation return (sampled policy)."""
    training_means: list[float]
    """Per seed, the mean of the 20 training rollouts' mean episode returns."""
    training_goal_rollouts: list[int]
    """Per seed, the training rollouts whose mean episode return was positive."""
    seconds: float
    """Wall time of the row: compilation, its share of pre-training, training, evaluation."""
    device: str
    """Where it ran."""
    code: str = "unknown"
    """The commit of the code that measured it (`+changes`: with uncommitted changes; `unknown`: not a git checkout or not recorded)."""
    training_rollout_means: list[list[float]] = dataclasses.field(default_factory=list)
    """Per seed, the mean return of each training rollout's 5 episodes `[20]` (sampled policy); empty in rows stored before it was kept."""
    compile_seconds: float | None = None
    """Of `seconds`: making the row's programs (tracing, lowering, compiling or reading them from the persistent cache); None in rows stored before it was kept, as the three below."""
    cache_hits: int | None = None
    """Programs read from the persistent compilation cache."""
    pretraining_seconds: float | None = None
    """Of `seconds`: running the transition pre-training, compilation excluded (0: none, or shared with an earlier row)."""
    training_seconds: float | None = None
    """Of `seconds`: running the training program, compilation excluded."""
    evaluation_seconds: float | None = None
    """Of `seconds`: running the evaluation, compilation excluded."""


def pretraining_settings(config: TrainConfig) -> tuple:
    """What CNAP's pre-training on random episodes depends on (`Trainer.pretrained`): rows that
    share these share one pre-training."""
    agent = config.agent
    return (agent.num_bins, agent.hidden_size, agent.embedding_size, agent.transition_hidden_size,
            agent.transition_hinge, agent.transition_sigma, agent.pretrain_episodes, agent.pretrain_epochs,
            agent.pretrain_minibatch_size, config.normalization, config.ppo.learning_rate)


def measure(variant: Variant, settings: Settings, pretrained: dict[tuple, PretrainedTransition], code: str) -> Row:
    """Trains and evaluates every seed of `variant` in one program.

    CNAP's pre-training runs once per `pretraining_settings`, for all seeds, and is kept in
    `pretrained`; its time counts to the first row that needs it.
    """
    config = variant.config(settings.seeds, settings.eval_episodes, settings.seed)
    start = time.perf_counter()
    phases = PhaseSeconds(running={"pretraining": 0.0})

    def timed(phase: str, run: Callable[[], Any]) -> Any:
        """`run()`, its seconds counted to `phase` of `phases`."""
        with phases.timed(phase):
            return jax.block_until_ready(run())

    trainer = make_train(config)
    keys = train_keys(config)
    shared = None
    if config.agent.kind == "cnap":
        pretraining = pretraining_settings(config)
        if pretraining not in pretrained:
            pretrained[pretraining] = timed("pretraining", lambda: jax.jit(vmap_seeds(trainer.pretrained))(keys))
        shared = pretrained[pretraining]
    states, metrics = timed("training", lambda: jit_train_seeds(trainer)(keys, shared))
    training_returns = jax.device_get(metrics["train/episode_return"])  # [S, 20]
    returns = timed("evaluation", lambda: evaluate_seeds(
        trainer.agent, states.params, states.obs_stats, eval_keys(config),
        env=make_env("mountaincar", settings.eval_episodes), config=config, modes=("sampled",),
    )["sampled"])  # [S, E]
    return Row(
        mean=float(returns.mean()),
        std=float(returns.std()),
        seed_means=returns.mean(axis=1).tolist(),
        training_means=np.nanmean(training_returns, axis=1).tolist(),
        training_goal_rollouts=(training_returns > 0).sum(axis=1).tolist(),
        seconds=time.perf_counter() - start,
        device=jax.devices()[0].device_kind,
        code=code,
        training_rollout_means=training_returns.tolist(),
        compile_seconds=phases.compile_seconds,
        cache_hits=phases.cache_hits,
        pretraining_seconds=phases.running["pretraining"],
        training_seconds=phases.running["training"],
        evaluation_seconds=phases.running["evaluation"],
    )


def tree_leaves(variant: Variant) -> int:
    """Leaves of the expand-all tree on MountainCar's one action dimension (0 without a tree)."""
    return 0 if variant.agent in ("ppo", "ppo_transe") else variant.bins**variant.gnn_steps


def load_store(results_dir: Path) -> tuple[dict, dict[str, Row]]:
    """The store's settings and rows ({} and {} if there is none yet)."""
    store = results_dir / "mountaincar_rows.json"
    if not store.exists():
        return {}, {}
    try:
        saved = json.loads(store.read_text())
        settings = saved["settings"]
        if not all(type(settings.get(field.name)) is int for field in dataclasses.fields(Settings)):
            raise TypeError(f"its settings {settings} are not whole numbers of seeds, episodes and the base seed")
        return settings, {key: Row(**row) for key, row in saved["rows"].items()}
    except (ValueError, KeyError, TypeError, AttributeError) as error:  # Truncated, edited, or of another script's version.
        raise ScriptRefusal(f"{store} does not read as this script's store of rows ({type(error).__name__}: {error}); "
                            "restore it (git checkout, if it is committed) or choose another --results-dir.") from None


def run_measure(args: Measure) -> None:
    check_script_arguments({"--seeds": args.seeds, "--eval-episodes": args.eval_episodes}, {"--results-dir": args.results_dir})
    args.results_dir.mkdir(parents=True, exist_ok=True)
    store = args.results_dir / "mountaincar_rows.json"
    settings = dataclasses.asdict(Settings(args.seeds, args.eval_episodes, args.seed))
    saved_settings, rows = load_store(args.results_dir)
    if saved_settings and saved_settings != settings:
        raise ScriptRefusal(f"{store} holds rows measured with {saved_settings}, not {settings}; choose another --results-dir.")
    if args.compilation_cache is not None:
        use_compilation_cache(args.compilation_cache)
    pretrained: dict[tuple, PretrainedTransition] = {}
    code = code_version()  # Before the first row rewrites the tracked results.
    start = time.perf_counter()
    for table in args.tables:
        for variant in TABLES[table][1]:
            if variant.key in rows:
                continue
            if args.max_tree_leaves is not None and tree_leaves(variant) > args.max_tree_leaves:
                print(f"skipped {variant.key}: {tree_leaves(variant)} tree leaves > --max-tree-leaves {args.max_tree_leaves}", flush=True)
                continue
            try:
                row = measure(variant, Settings(args.seeds, args.eval_episodes, args.seed), pretrained, code)
            except ExecutorLoadError as error:
                print(f"skipped {variant.key}: {error}", flush=True)
                continue
            # Re-read the store: another process may have added rows meanwhile.
            rows = {**load_store(args.results_dir)[1], variant.key: row}
            write_atomically(store, json.dumps({"settings": settings, "rows": {k: dataclasses.asdict(v) for k, v in rows.items()}}, indent=1))
            solved = solved_seeds(row.seed_means)
            print(f"{variant.key}: {row.mean:.2f} +- {row.std:.2f}, {solved}/{args.seeds} seeds solved, {row.seconds:.0f} s "
                  f"(compilation {row.compile_seconds:.0f} s with {row.cache_hits} cache hits, pre-training "
                  f"{row.pretraining_seconds:.0f} s, training {row.training_seconds:.0f} s, evaluation {row.evaluation_seconds:.0f} s)",
                  flush=True)
    print(f"done in {time.perf_counter() - start:.0f} s; {len(rows)} rows in {store}")


def solved_seeds(seed_means) -> int:
    """How many seeds solved the task: a positive mean return, where the goal's +100 outweighs the action cost."""
    return int((np.asarray(seed_means) > 0).sum())


def authors_reading(row: Row) -> np.ndarray:
    """Per seed, the largest of the 20 training rollouts' mean returns `[S]`: the authors' code's
    "largest average reward" (the max over updates of a per-update mean stochastic return)."""
    return np.nanmax(np.asarray(row.training_rollout_means), axis=1)


def median(scores: np.ndarray) -> str:
    """The median of `scores`, signed, or 'none (no such seed)' where there is none."""
    return f"{np.median(scores):+.1f}" if scores.size else "none (no such seed)"


def write_report(args: Report) -> None:
    """`mountaincar.md` and `mountaincar_per_seed.csv` from the store; unmeasured rows say so."""
    from cnap_jax import stats  # Here only: the measuring machine need not have rliable.

    settings, rows = load_store(args.results_dir)
    if not rows:
        raise ScriptRefusal(f"no rows in {args.results_dir / 'mountaincar_rows.json'}; run `measure` first.")
    if settings["seeds"] < 2:
        raise ScriptRefusal(f"{args.results_dir / 'mountaincar_rows.json'} holds rows of 1 seed; the intervals need 2 or more: "
                            "measure into another --results-dir with --seeds 2 or more.")
    seeds = {key: np.asarray(row.seed_means) for key, row in rows.items()}

    def improvement(variant: Variant, against: Variant) -> str:
        if variant.key not in rows or against.key not in rows:
            return "n/a"
        return stats.probability_of_improvement(seeds[variant.key], seeds[against.key]).text()

    def solved_difference(variant: Variant, against: Variant) -> str:
        if variant.key not in rows or against.key not in rows:
            return "n/a"
        x, y = seeds[variant.key], seeds[against.key]
        return stats.success_rate_difference(solved_seeds(x), len(x), solved_seeds(y), len(y)).text()

    lines = [
        "# MountainCarContinuous-v0: ours beside the paper's", "",
        f"{settings['seeds']} seeds x {settings['eval_episodes']} evaluation episodes per row, sampled policy. Each seed's "
        "score is its mean evaluation return; 'mean' and 'IQM' (the mean of the middle 50% of seeds) are over seeds, with "
        "95% stratified-bootstrap intervals (rliable, `cnap_jax.stats`). A seed is solved when its score is positive (the "
        "goal's +100 outweighs the action cost); its interval is Wilson's. 'P(> PPO)' is the probability that a seed of "
        "the row beats a seed of the PPO Baseline row with the same bins, init and preset (0.5: no difference), with its "
        "bootstrap interval. 'Authors' reading' is the number the authors' code reports, its \"largest average reward\", "
        "read from the same runs: per seed, the largest of the 20 training rollouts' mean returns (5 episodes each, "
        "sampled policy; rollout k acts with the parameters after k - 1 updates, where the authors' code evaluates after "
        "each update, on 100 episodes by default), then the mean over seeds; a max over noisy 5-episode means reads "
        "higher than a max over 100-episode means would. 'Paper': mean +- std over its 10 seeds. Seconds: the row's wall "
        "time (compilation, training, evaluation; the transition pre-training, shared by the CNAP rows with the same "
        "pre-training settings, counts to the first of them in a process).", "",
        "Commands: `python experiments/mountaincar.py measure --seeds 50` (measures the rows missing from "
        "`mountaincar_rows.json`), then `python experiments/mountaincar.py report`. CNAP-B uses our `binary` executor "
        "(a 20-state line, left and right moves) unless the row says `graph cartpole_tree` (the authors' depth-10 binary "
        "tree). The 10-seed rows measured before are in `mountaincar_10seeds/`.", "",
    ]
    header = ("| model | bins | GNN steps | changes | mean [95% CI] | IQM [95% CI] | seeds solved [95% CI] | P(> PPO) [95% CI] "
              "| paper | authors' reading [95% CI] | seconds | device | code |")
    unmeasured = [name for name, (_, variants) in TABLES.items() if not any(v.key in rows for v in variants)]
    for name, (title, variants) in TABLES.items():
        if name in unmeasured:
            continue
        lines += [f"## {title}", "", header, "|" + "---|" * 13]
        for variant in variants:
            paper = PAPER.get(variant)
            paper_text = f"{paper[0]:.2f} +- {paper[1]:.2f}" if paper else "n/a"
            start = f"| {variant.label} | {variant.bins} | {variant.gnn_steps} | {variant.changes} |"
            row = rows.get(variant.key)
            if row is None:
                lines.append(f"{start} not run | | | | {paper_text} | | | | |")
                continue
            score = seeds[variant.key]
            solved = solved_seeds(score)
            rate = stats.success_rate(solved, len(score))
            better = "" if variant.agent == "ppo" else improvement(variant, variant.ppo_reference)
            reading = stats.mean(authors_reading(row)).text() if row.training_rollout_means else "not kept"
            lines.append(
                f"{start} {stats.mean(score).text()} | {stats.iqm(score).text()} | {solved}/{len(score)} "
                f"[{rate.low:.2f}, {rate.high:.2f}] | {better} | {paper_text} | {reading} | {row.seconds:.0f} | {row.device} | {row.code} |"
            )
        if title.startswith("Table 1"):
            lines += ["", "The authors' released code, measured outside the project (10 seeds, their README's arguments on a "
                      "2-core CPU, 5 test episodes per check instead of 100, three patches needed to run it); their reported "
                      "number, mean +- std over seeds:", "", "| model | authors' code | seeds solved |", "|---|---|---|"]
            lines += [f"| {LABELS[agent]} | {mean:.2f} +- {std:.2f} | 0/10 |" for agent, (mean, std) in AUTHORS_CODE.items()]
        lines.append("")
    if unmeasured:
        lines += [f"Not measured in this store: {', '.join(TABLES[name][0].split(':')[0] for name in unmeasured)}.", ""]
    every_seed = np.concatenate(list(seeds.values()))
    solved_scores, unsolved_scores = every_seed[every_seed > 0], every_seed[every_seed <= 0]
    lines += ["## Is it the planning? Probabilities of improvement, 10 bins", "",
              "'Solved, row - against': the difference of the two rows' solved-seed rates, with Newcombe's hybrid score "
              f"interval (built from the two Wilson intervals). Read both columns: scores are bimodal (over all rows, the "
              f"solved seeds' median is {median(solved_scores)}, the others' "
              f"{median(unsolved_scores)}), and P(row > against) weighs a pair of unsolved seeds, "
              "one a fraction of a point above the other, as much as a solved seed against an unsolved one.", "",
              "| row | against | question | P(row > against) [95% CI] | solved, row - against [95% CI] |", "|---|---|---|---|---|"]
    for variant, against, question in PLANNING_COMPARISONS:
        name = lambda v: f"{v.label}" + (f" ({v.changes})" if v.changes else "")  # noqa: E731
        lines.append(f"| {name(variant)} | {name(against)} | {question} | {improvement(variant, against)} "
                     f"| {solved_difference(variant, against)} |")
    lines.append("")
    per_seed = io.StringIO()
    writer = csv.writer(per_seed)
    writer.writerow(["row", "seed", "mean_return", "mean_training_return", "training_rollouts_reaching_goal", "largest_training_rollout_mean"])
    for key, row in rows.items():
        largest = authors_reading(row) if row.training_rollout_means else [float("nan")] * len(row.seed_means)
        for seed, values in enumerate(zip(row.seed_means, row.training_means, row.training_goal_rollouts, largest)):
            writer.writerow([key, seed, f"{values[0]:.4f}", f"{values[1]:.4f}", values[2], f"{values[3]:.4f}"])
    write_atomically(args.results_dir / "mountaincar.md", "\n".join(lines))
    write_atomically(args.results_dir / "mountaincar_per_seed.csv", per_seed.getvalue())
    print(f"wrote {args.results_dir / 'mountaincar.md'} ({len(rows)} rows)")


def main(command: Measure | Report) -> None:
    if isinstance(command, Measure):
        try:
            run_measure(command)
        except KeyboardInterrupt:
            print(f"interrupted; the rows measured before are in {command.results_dir / 'mountaincar_rows.json'}, "
                  "and the same command measures the others.", file=sys.stderr)
            exit_process(128 + signal.SIGINT)
    else:
        write_report(command)


if __name__ == "__main__":
    run_script(lambda: main(tyro.cli(Union[  # noqa: UP007 (tyro reads the subcommands from a Union)
        Annotated[Measure, tyro.conf.subcommand("measure")],
        Annotated[Report, tyro.conf.subcommand("report")],
    ])))
