"""CEM in the world models, one jitted program per iteration (paper §3.1-3.2, App. B.3).

One `iteration(state, agent, key, starts) -> (state, metrics)`:

  1. pick `n_rollouts` starts; roll the policy (its EMA parameters) out in the world model:
     the employee in the EWM for <= `max_steps` steps, or the manager in the MWM (one
     subgoal = one employee episode in the EWM) for <= `subgoal_budget` subgoals; with
     probability `exploration` a step's action (subgoal) is a random one instead;
  2. weight every (s, a) of a trajectory that succeeded (employee: f_sg on its subgoal;
     manager: the goal item is held) by 1/|traj|, and a random `keep_failed` share of the
     failed trajectories by `kept_failure_weight`/|traj|;
  3. put the weighted tuples in a replay buffer of `buffer_size` (appended until full,
     then written over random slots);
  4. `updates_per_rollout` Adam steps on the NLL (or, with `imitation_loss`, on the
     imitation objective itself) of batches drawn with probability
     proportional to the weights (the reciprocal weighting): all from this rollout's tuples
     until the buffer holds `replay_after` tuples, then `replay_share` from the buffer and
     the rest from this rollout; no update when nothing has a weight;
  5. EMA: rollout params <- (1 - tau) rollout params + tau trained params.

Tokens -> encoder -> policy -> decode -> JAX parse -> EWM validity -> count-vector update
-> f_sg all happen inside, so the whole iteration is one XLA program. Only the trained
policy moves; the autoencoder, the EWM and (for the manager) the employee are frozen.

Drawing tuples in proportion to their weights and averaging their NLL has the same
expectation as the paper's weighted NLL over all tuples, -(1/|T|) sum_k w_k log pi(a_k|..).
The appendix does not say which parameters the EMA smooths; here the rollouts (and the
policy the stage returns) use the smoothed ones, the gradient steps the raw ones.

Kept failures: the appendix retains 15% of failed trajectories "to improve robustness"
and says no more. The reading here: a kept failure is weighted like a success of the same
length scaled by `kept_failure_weight`, so with weight w it is drawn w times as often per
tuple as a success (1.0, the default, weighs it as a success; 0 drops it again). Since the
batch rows are drawn in proportion to the weights and then count equally, the weight acts
on how often a kept failure is learnt from, not on the size of its gradient.

Options that bring the rollouts closer to the paper's method, each off by default (the
numbers of the defaults are those from before the options existed); see
`rollout.employee_rollout` / `manager_rollout` for what they do there:
  * `sampled_retry`, `resample_proposals`, `revert_unreached` (the MWM's revert);
  * `kept_failure_weight` (above), `imitation_loss` (the CEM step minimises the loss the
    policy was pretrained on, `training.steps.policy_loss`, latent-match term included,
    its target the autoencoder's latent of the tuple's tokens, as in imitation);
  * `ewm_threshold`, `ewm_valid_if_applied`: the EWM's acceptance (`policies.
    ewm_transition`); `ewm_gate` off: the network accepts everything (the strict
    symbolic step alone);
  * `learn_invalid_steps` (employee) / `learn_unreached_subgoals` (manager): off, a
    success's steps whose action was invalid (whose subgoal was not reached) get no
    weight, and the success's 1/|traj| counts the other steps only;
  * `greedy_rollout_manager` (manager, not the paper's): the rollouts' manager decodes
    greedily, so only exploration's random subgoals differ from what it already does;
  * `select_over_greedy` (manager, not the paper's): a success teaches only when the
    greedy manager, rolled out from the same start without exploration, fails there
    (`improvements`);
  * `world_model="true_env"`: the rollouts step the true env's rules instead of the EWM
    (not the method: a diagnostic of what the EWM's errors cost the CEM); the true env
    keeps what an unreached subgoal's episode did (`revert_unreached` is the MWM's), so a
    greedy manager episode there is the evaluation's game;
  * manager starts from given inventories (`TaskStarts.counts`, e.g. Φ0 states).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct

from scope_jax import parallel
from scope_jax.agents import policies, rollout
from scope_jax.agents.exploration import random_action_tokens, random_subgoal
from scope_jax.env import core
from scope_jax.env.types import Task
from scope_jax.models.policy import PolicyInputs, is_shared_text_io
from scope_jax.text.parse import parse_action
from scope_jax.text.render import render_counts, render_goal
from scope_jax.text.tokenizer import Tables
from scope_jax.training.steps import policy_loss
from scope_jax.world.compiled import World

# The world CEM rolls out in: the learned one (the EWM, and the MWM built on it), as the
# paper does, or the true env's rules, to measure what the EWM's errors cost.
WORLD_MODELS = ("learned", "true_env")
# `pipeline.budget.jsonable(..., identity=True)` leaves such a field out of a stage's identity while
# it holds its default (the behaviour of the runs made before it existed).
_ADDED_LATER = {"added_later": True}


@dataclasses.dataclass(frozen=True)
class CEMConfig:
    """App. B.3's options with its defaults (the manager's batch is 16: `manager_cem`)."""

    n_rollouts: int = 256  # trajectories per rollout phase (N_e)
    max_steps: int = 8  # employee steps per subgoal
    subgoal_budget: int = 10  # manager: subgoals per episode
    updates_per_rollout: int = 10  # "rollouts every 10 update steps"
    batch_size: int = 256  # tuples per gradient step
    learning_rate: float = 1e-4
    ema_tau: float = 0.1
    exploration: float = 0.1  # share of random actions (subgoals) in the rollouts
    buffer_size: int = 10_000
    replay_after: int = 4096  # tuples in the buffer before replay is mixed in
    replay_share: float = 0.9
    keep_failed: float = 0.15  # share of failed trajectories kept
    kept_failure_weight: float = 1.0  # a kept failure's weight relative to a success's
    retry: bool = True  # one retry per failed step
    greedy_employee: bool = True  # manager CEM: how the frozen employee decodes in the MWM
    sampled_retry: bool = False  # a greedy employee retries with a sample (else: no retry)
    resample_proposals: bool = False  # manager: redraw an unparseable / already-held subgoal
    revert_unreached: bool = False  # MWM: an unreached subgoal returns the start state
    imitation_loss: bool = False  # CEM step on the imitation objective (else the NLL alone)
    ewm_threshold: float = 0.0  # the EWM accepts an action when its logit exceeds this
    ewm_valid_if_applied: bool = False  # EWM: valid = accepted and applicable
    # Added after runs were made: at their defaults a stage's identity leaves them out.
    learn_invalid_steps: bool = dataclasses.field(default=True, metadata=_ADDED_LATER)
    learn_unreached_subgoals: bool = dataclasses.field(default=True, metadata=_ADDED_LATER)
    world_model: str = dataclasses.field(default="learned", metadata=_ADDED_LATER)
    # Share of each gradient batch drawn from the policy's imitation data (`demos` of the
    # iteration) instead of its own rollouts: a measured regulariser, not the paper's
    # method (0, the default, is its CEM: the rollouts' tuples alone).
    demonstration_share: float = dataclasses.field(default=0.0, metadata=_ADDED_LATER)
    # False: the EWM's network accepts every action, so the world model is its strict
    # symbolic step alone. Measured on cpu seed 0, that step meets the EWM target on the
    # sampled employee's actions (0.986 accurate, 1.7% of valid ones rejected) where the
    # calibrated gate gives 0.928 / 9.0%: the network, ANDed with the rules, only rejects.
    ewm_gate: bool = dataclasses.field(default=True, metadata=_ADDED_LATER)
    # Manager CEM: True, the rollouts' manager decodes greedily (exploration's random
    # subgoals alone vary it), so a success teaches only the greedy proposals (which the
    # greedy evaluation already makes) and the random ones that worked. False (the
    # paper's): proposals are sampled, and a success also teaches the sampled ones.
    greedy_rollout_manager: bool = dataclasses.field(default=False, metadata=_ADDED_LATER)
    # Manager CEM, not the paper's (a measured departure from "every success, 1/|traj|"):
    # each start is also rolled out once by the greedy manager without exploration, and a
    # success teaches only where that greedy episode failed. From Φ0 starts the rollouts
    # succeed 0.69-1.00 an iteration, so the paper's filter keeps nearly everything and
    # the CEM re-fits what the greedy manager already does; this keeps the improvements.
    select_over_greedy: bool = dataclasses.field(default=False, metadata=_ADDED_LATER)

    def __post_init__(self):
        checks = {
            "n_rollouts": self.n_rollouts >= 1, "max_steps": self.max_steps >= 1,
            "subgoal_budget": self.subgoal_budget >= 1,
            "updates_per_rollout": self.updates_per_rollout >= 1,
            "batch_size": self.batch_size >= 1, "buffer_size": self.buffer_size >= 1,
            "ema_tau": 0.0 < self.ema_tau <= 1.0, "exploration": 0.0 <= self.exploration <= 1.0,
            "replay_share": 0.0 <= self.replay_share <= 1.0,
            "keep_failed": 0.0 <= self.keep_failed <= 1.0,
            "kept_failure_weight": self.kept_failure_weight >= 0.0,
            "world_model": self.world_model in WORLD_MODELS,
            "demonstration_share": 0.0 <= self.demonstration_share <= 1.0,
        }  # fmt: skip
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"invalid CEMConfig field(s): {', '.join(bad)} ({self})")


def employee_cem(**overrides) -> CEMConfig:
    return CEMConfig(**overrides)


def manager_cem(**overrides) -> CEMConfig:
    return CEMConfig(**{"n_rollouts": 16, "batch_size": 16, **overrides})


@struct.dataclass
class Starts:
    """Employee starts (Φ0 rows), leading axis N: the two states, the subgoal, the task."""

    prev_counts: jnp.ndarray  # [N, I]
    counts: jnp.ndarray  # [N, I]
    seen: jnp.ndarray  # [N, I] the subgoal as the employee sees it
    true: jnp.ndarray  # [N, I] the subgoal completion is checked on
    goal: jnp.ndarray  # [N]
    commands: jnp.ndarray  # [N, M]


@struct.dataclass
class TaskStarts:
    """Manager starts: tasks, from the empty inventory or from given ones.

    `counts` ([N, I], optional): the start inventories (e.g. the states s of Φ0 rows, as
    the paper's manager RL samples them); None: empty. `prev_counts` ([N, I], optional):
    the state before each (the manager's s_{t-1}); None: the start itself."""

    goal: jnp.ndarray  # [N]
    commands: jnp.ndarray  # [N, M]
    counts: jnp.ndarray | None = None
    prev_counts: jnp.ndarray | None = None


@struct.dataclass
class Tuples:
    """(s, a) tuples as the policy reads them: latents, command ids, target tokens, weight."""

    goal: jnp.ndarray  # [..., d]
    state_prev: jnp.ndarray  # [..., d]
    state: jnp.ndarray  # [..., d]
    commands: jnp.ndarray  # [..., M] int32 ids, -1 padded
    tokens: jnp.ndarray  # [..., L] int32
    weight: jnp.ndarray  # [...] float32, 0: not a training tuple

    def inputs(self, command_latents) -> PolicyInputs:
        mask = self.commands >= 0
        latents = jnp.where(mask[..., None], command_latents[jnp.maximum(self.commands, 0)], 0.0)
        return PolicyInputs(commands=latents, command_mask=mask, goal=self.goal,
                            state_prev=self.state_prev, state=self.state)  # fmt: skip


@struct.dataclass
class CEMState:
    params: dict  # the trained policy's parameters (gradient steps move these)
    ema: dict  # their EMA: the rollout policy
    opt_state: optax.OptState
    buffer: Tuples  # [buffer_size]
    filled: jnp.ndarray  # [] tuples in the buffer
    iteration: jnp.ndarray  # []

    @property
    def step(self):  # what checkpoints call the step: the iterations done
        return self.iteration


def policy_optimizer(config: CEMConfig, policy_config):
    """Adam on the policy's own parameters (the decoder's shared text I/O is frozen)."""

    def labels(params):
        flat = jax.tree_util.tree_flatten_with_path(params)[0]
        names = [tuple(getattr(k, "key", str(k)) for k in path) for path, _ in flat]
        frozen = [policy_config.share_text_io and is_shared_text_io(n) for n in names]
        treedef = jax.tree_util.tree_structure(params)
        return jax.tree_util.tree_unflatten(treedef, ["frozen" if f else "train" for f in frozen])

    return optax.multi_transform(
        {"train": optax.adam(config.learning_rate), "frozen": optax.set_to_zero()}, labels
    )


def empty_tuples(n: int, latent_dim: int, max_commands: int, length: int) -> Tuples:
    return Tuples(
        goal=jnp.zeros((n, latent_dim)), state_prev=jnp.zeros((n, latent_dim)),
        state=jnp.zeros((n, latent_dim)), commands=jnp.full((n, max_commands), -1, jnp.int32),
        tokens=jnp.zeros((n, length), jnp.int32), weight=jnp.zeros((n,)),
    )  # fmt: skip


def add_to_buffer(buffer: Tuples, filled, fresh: Tuples, key):
    """The weighted tuples of `fresh` ([N]) into the buffer: appended while there is room,
    then over random slots (the appendix's random replacement)."""
    size = buffer.weight.shape[0]
    take = fresh.weight > 0
    rank = jnp.cumsum(take) - 1
    slot = jnp.where(filled + rank < size, filled + rank,
                     jax.random.randint(key, take.shape, 0, size))  # fmt: skip
    slot = jnp.where(take, slot, size)  # out of range: dropped
    buffer = jax.tree.map(lambda b, f: b.at[slot].set(f, mode="drop"), buffer, fresh)
    return buffer, jnp.minimum(filled + jnp.sum(take), size).astype(jnp.int32)


def _draw(key, tuples: Tuples, n: int):
    """n indices drawn in proportion to the weights, and whether any weight is positive."""
    logits = jnp.where(tuples.weight > 0, jnp.log(jnp.maximum(tuples.weight, 1e-30)), -jnp.inf)
    any_weight = jnp.any(tuples.weight > 0)
    index = jax.random.categorical(key, jnp.where(any_weight, logits, 0.0), shape=(n,))
    return index, any_weight


def trajectory_weights(active, success) -> jnp.ndarray:
    """[B, T]: 1/|traj| on every step of a trajectory marked `success`, else 0."""
    length = active.sum(1)
    per_trajectory = jnp.where(success & (length > 0), 1.0 / jnp.maximum(length, 1), 0.0)
    return active * per_trajectory[:, None]


def learning_weights(active, success, kept, kept_failure_weight: float) -> jnp.ndarray:
    """[B, T]: successes at 1/|traj|, kept failures at `kept_failure_weight`/|traj|."""
    if kept_failure_weight == 1.0:  # the two are weighed alike: today's expression
        return trajectory_weights(active, success | kept)
    return trajectory_weights(active, success) + kept_failure_weight * trajectory_weights(
        active, kept & ~success
    )


# ---------------------------------------------------------------------------------------
# Collectors: rollouts in the world models -> tuples
# ---------------------------------------------------------------------------------------


def exploring_employee(act, world: World, tables: Tables, rate: float):
    """`act` with probability `rate` replaced by a random action of the task."""
    if rate <= 0:
        return act
    act = rollout.as_employee(act)

    def mix(key, view, chosen):
        k_act, k_coin, k_random = jax.random.split(key, 3)
        tokens, action = chosen(k_act)
        random_tokens = random_action_tokens(world, tables, k_random, view.commands,
                                             tokens.shape[-1])  # fmt: skip
        use = jax.random.bernoulli(k_coin, rate)
        tokens = jnp.where(use, random_tokens, tokens)
        return tokens, jax.tree.map(lambda a, b: jnp.where(use, a, b),
                                    parse_action(tables, random_tokens), action)  # fmt: skip

    def explore(key, view):
        return mix(key, view, lambda k: act(k, view))

    if not act.cached:
        return rollout.Employee(explore)

    def explore_encoded(key, view, latents):  # keep the rollouts' cached-latent fast path
        return mix(key, view, lambda k: act.act_encoded(k, view, latents))

    return rollout.Employee(explore, act.encode, explore_encoded)


def exploring_manager(propose, world: World, tables: Tables, rate: float, length: int,
                      shown_to_true=None):  # fmt: skip
    """`propose` with probability `rate` replaced by a random subgoal of the task.

    The random subgoal is drawn in true items (from the task's commands); under a
    remapped-names variant (`shown_to_true`, as in `policies.manager_fn`) it is shown to
    the employee, and rendered, in the names the agents see, like the manager's own."""
    if rate <= 0:
        return propose

    def explore(key, view):
        k_propose, k_coin, k_random = jax.random.split(key, 3)
        tokens, seen, true, ok = propose(k_propose, view)
        subgoal = random_subgoal(world, tables, k_random, view.commands, length)
        # seen[j] = true[shown_to_true[j]]: the inverse of manager_fn's unmapping.
        shown = subgoal if shown_to_true is None else jnp.take(subgoal, shown_to_true, axis=-1)
        use = jax.random.bernoulli(k_coin, rate)
        pick = lambda a, b: jnp.where(use, a, b)  # noqa: E731
        return (pick(render_counts(tables, shown, tokens.shape[-1]), tokens),
                pick(shown, seen), pick(subgoal, true), pick(jnp.bool_(True), ok))  # fmt: skip

    return rollout.Manager(explore)


def task_state(world: World, goal, commands, counts):
    """The env state of a task with the inventory `counts`."""
    task = Task(goal=goal, commands=commands,
                n_commands=jnp.sum(commands >= 0).astype(jnp.int32))  # fmt: skip
    return core.state_from_counts(world, task, counts)


def employee_episode(models, world, tables, config: CEMConfig, agent, key, start: Starts):
    """One employee episode in the EWM from one start, exploring at `config.exploration`."""
    state = task_state(world, start.goal, start.commands, start.counts)
    prev = task_state(world, start.goal, start.commands, start.prev_counts)
    act = exploring_employee(policies.employee_fn(models, agent, tables), world, tables,
                             config.exploration)  # fmt: skip
    return rollout.employee_rollout(
        key, act, world_transition(models, agent, world, tables, config), state, prev,
        start.seen, start.true, config.max_steps, config.retry,
        sampled_retry=config.sampled_retry,
    )  # fmt: skip


def world_transition(models, agent, world, tables, config: CEMConfig) -> rollout.Transition:
    """The world the rollouts step: the EWM (with the config's acceptance options), or the
    true env's rules under `world_model="true_env"`."""
    if config.world_model == "true_env":
        return rollout.env_transition(world)
    threshold = config.ewm_threshold if config.ewm_gate else -jnp.inf
    return policies.ewm_transition(models, agent, world, tables, threshold,
                                   config.ewm_valid_if_applied)  # fmt: skip


def manager_episode(models, world, tables, config: CEMConfig, agent, key, start: TaskStarts,
                    shown_to_true=None, greedy_manager: bool = False):  # fmt: skip
    """One manager episode in the MWM: each subgoal is an employee episode in the EWM,
    from the start's inventory (`TaskStarts.counts`; empty when it has none).  The manager
    samples its proposals as CEM's rollouts do; `greedy_manager` decodes them greedily, as
    the true-env evaluation does (to compare the MWM with the world)."""
    counts = jnp.zeros(world.n_items, jnp.int32) if start.counts is None else start.counts
    state = task_state(world, start.goal, start.commands, counts)
    prev = None
    if start.prev_counts is not None:
        prev = task_state(world, start.goal, start.commands, start.prev_counts)
    propose = exploring_manager(policies.manager_fn(models, agent, tables, greedy=greedy_manager,
                                                    shown_to_true=shown_to_true),
                                world, tables, config.exploration, models.length,
                                shown_to_true)  # fmt: skip
    employee = policies.employee_fn(models, agent, tables, greedy=config.greedy_employee)
    return rollout.manager_rollout(
        key, propose, employee, world_transition(models, agent, world, tables, config), state,
        config.subgoal_budget, config.max_steps, config.retry,
        sampled_retry=config.sampled_retry, resample_proposals=config.resample_proposals,
        # The revert is the MWM's ("otherwise, the initial state is returned"): stepping the
        # true env's rules, an episode keeps the state it reached, as the evaluation does.
        revert_unreached=config.revert_unreached and config.world_model != "true_env",
        prev_state=prev,
    )  # fmt: skip


def greedy_manager_episodes(models, world, tables, config: CEMConfig, agent, keys,
                            starts: TaskStarts, shown_to_true=None):  # fmt: skip
    """[N] episodes in the MWM of the greedy manager without exploration, one key per start:
    `select_over_greedy`'s baseline, and the stages' MWM figure (`pipeline.starts`)."""
    greedy = dataclasses.replace(config, exploration=0.0)
    return jax.vmap(lambda k, b: manager_episode(models, world, tables, greedy, agent, k, b,
                                                 shown_to_true, greedy_manager=True))(
        keys, starts)  # fmt: skip


def _command_ids(models, commands):
    width = models.max_commands
    return (
        jnp.full(commands.shape[:-1] + (width,), -1, jnp.int32)
        .at[..., : commands.shape[-1]]
        .set(commands[..., :width])
    )


def _tuples_of_views(models, agent, tables, views, tokens, weights, goal_latent):
    """[B, T] views -> flat Tuples ([B*T]), states encoded by the frozen autoencoder."""
    flat = lambda x: x.reshape((-1,) + x.shape[2:])  # noqa: E731
    views = jax.tree.map(flat, views)
    encode = jax.vmap(lambda c: policies.encode_counts(models, agent, tables, c))
    return Tuples(
        goal=jax.lax.stop_gradient(goal_latent(views)),
        state_prev=jax.lax.stop_gradient(encode(views.prev_counts)),
        state=jax.lax.stop_gradient(encode(views.counts)),
        commands=_command_ids(models, views.commands),
        tokens=flat(tokens).astype(jnp.int32),
        weight=flat(weights),
    )


def learnt_steps(active, did_its_job, learn_failed: bool) -> jnp.ndarray:
    """[B, T]: the steps a trajectory teaches: every `active` step, or (`learn_failed` off)
    only those that `did_its_job` (an employee's valid actions, a manager's reached
    subgoals), so that a success does not also teach the failures it recovered from."""
    return active if learn_failed else active & did_its_job


def improvements(learnt, success, baseline_success) -> jnp.ndarray:
    """[B, T]: the steps of `learnt` left to teach when a success counts only where the
    baseline episode from the same start failed: a success the baseline also reaches
    teaches nothing. Failures keep their steps (whether a failure is learnt at all is the
    kept-failure draw's business)."""
    return learnt & ~(success & baseline_success)[:, None]


def employee_collector(models, world: World, tables: Tables, config: CEMConfig):
    """(agent, key, starts [B]) -> (traces, success [B], active [B, T], tuples builder)."""

    def collect(agent, key, batch: Starts):
        keys = jax.random.split(key, batch.goal.shape[0])
        traces = jax.vmap(
            lambda k, b: employee_episode(models, world, tables, config, agent, k, b)
        )(keys, batch)
        metrics = {
            "success": jnp.mean(traces.reached),
            "mean_steps": jnp.mean(traces.steps),
            "invalid_rate": jnp.sum(traces.invalid) / jnp.maximum(jnp.sum(traces.steps), 1),
        }

        def tuples(weights):
            encode = jax.vmap(lambda c: policies.encode_counts(models, agent, tables, c))
            return _tuples_of_views(models, agent, tables, traces.view, traces.tokens, weights,
                                    lambda v: encode(v.target))  # fmt: skip

        learnt = learnt_steps(traces.active, traces.valid, config.learn_invalid_steps)
        return traces.reached, learnt, tuples, metrics

    return collect


def manager_collector(models, world: World, tables: Tables, config: CEMConfig,
                      shown_to_true=None):  # fmt: skip
    def collect(agent, key, batch: TaskStarts):
        keys = jax.random.split(key, batch.goal.shape[0])
        traces = jax.vmap(lambda k, b: manager_episode(
            models, world, tables, config, agent, k, b, shown_to_true,
            greedy_manager=config.greedy_rollout_manager))(keys, batch)  # fmt: skip
        metrics = {
            "success": jnp.mean(traces.success),
            "subgoal_success": jnp.sum(traces.reached) / jnp.maximum(jnp.sum(traces.active), 1),
            "mean_steps": jnp.mean(traces.steps),
            "invalid_rate": jnp.sum(traces.invalid) / jnp.maximum(jnp.sum(traces.steps), 1),
        }

        def goal_latent(views):
            tokens = jax.vmap(lambda g: render_goal(tables, g, models.length))(views.goal)
            return policies.encode_tokens(models, agent, tokens)

        def tuples(weights):
            return _tuples_of_views(models, agent, tables, traces.view, traces.tokens, weights,
                                    goal_latent)  # fmt: skip

        learnt = learnt_steps(traces.active, traces.reached, config.learn_unreached_subgoals)
        if config.select_over_greedy:
            # The baseline: the greedy manager without exploration from the same starts, on
            # keys of its own (a sampled retry or a redrawn proposal draws from them).
            baseline_keys = jax.random.split(jax.random.fold_in(key, 1), batch.goal.shape[0])
            baseline = greedy_manager_episodes(models, world, tables, config, agent,
                                               baseline_keys, batch, shown_to_true)  # fmt: skip
            learnt = improvements(learnt, traces.success, baseline.success)
            metrics["greedy_success"] = jnp.mean(baseline.success)
            metrics["improvements"] = jnp.mean(traces.success & ~baseline.success)
        return traces.success, learnt, tuples, metrics

    return collect


# ---------------------------------------------------------------------------------------
# The iteration
# ---------------------------------------------------------------------------------------


def make_iteration(models, world: World, tables: Tables, config: CEMConfig, role: str,
                   mesh=None, shown_to_true=None):  # fmt: skip
    """`(init, iteration)` for `role` "employee" (CEM in the EWM) or "manager" (in the MWM).

    `init(policy_params) -> CEMState`; `iteration(state, agent, key, starts, demos=None)
    -> (state, metrics)`, pure and jittable, `agent` the `AgentParams` whose other members
    are frozen, `demos` the policy's imitation tuples (`Tuples`, needed when
    `demonstration_share` > 0). `iteration.learn(state, agent, key, success, active,
    tuples_fn, demos=None)` is steps 2-5 alone (the Python-loop reference implementation in
    the tests calls it).

    With a `mesh` (`scope_jax.parallel`), the rollouts and each update's drawn rows are
    split over its devices along the batch axis and everything else is replicated: the
    same program, partitioned by XLA, equal to one device's to float tolerance.
    `shown_to_true` ([I], manager only): the remap-p variants' name mapping, so that the
    MWM checks completion on the true subgoal (`policies.manager_fn`)."""
    if role not in ("employee", "manager"):
        raise ValueError(f"unknown CEM role {role!r}; valid: employee, manager")
    if config.select_over_greedy and role != "manager":
        raise ValueError(
            "CEMConfig.select_over_greedy is a manager-CEM option; the employee's "
            "CEM has no greedy baseline episode"
        )
    if mesh is not None:
        parallel.check_divisible(config.n_rollouts, mesh, "n_rollouts")
        parallel.check_divisible(config.batch_size, mesh, "the CEM batch_size")
    policy = getattr(models, role)
    optimizer = policy_optimizer(config, policy.config)
    if role == "employee":
        collect = employee_collector(models, world, tables, config)
    else:
        collect = manager_collector(models, world, tables, config, shown_to_true)
    n_demos = int(round(config.demonstration_share * config.batch_size))
    n_replay = int(round(config.replay_share * (config.batch_size - n_demos)))

    def init(policy_params) -> CEMState:
        buffer = empty_tuples(config.buffer_size, policy.config.latent_dim, models.max_commands,
                              policy.config.max_len)  # fmt: skip
        return CEMState(params=policy_params, ema=policy_params,
                        opt_state=optimizer.init(policy_params), buffer=buffer,
                        filled=jnp.int32(0), iteration=jnp.int32(0))  # fmt: skip

    def loss_fn(params, agent, inputs, tokens, row_weight, key):
        """The loss of one batch of drawn rows (`row_weight` 1: a drawn row, 0: none)."""
        if config.imitation_loss:
            # The imitation step's own loss on the same batch; the latent-match target is,
            # as there, the frozen autoencoder's latent of the target text.
            target = jax.lax.stop_gradient(policies.encode_tokens(models, agent, tokens))
            batch = {f: getattr(inputs, f) for f in PolicyInputs.__dataclass_fields__}
            batch |= {"tokens": tokens, "weight": row_weight, "target_latent": target}
            return policy_loss(policy, params, batch, key)[0]
        logp = policy.forward(params, key, inputs, tokens, train=True)["log_prob"]
        return -jnp.sum(row_weight * logp) / jnp.maximum(jnp.sum(row_weight), 1.0)

    def learn(state: CEMState, agent, key, success, active, tuples_fn, demos=None):
        if n_demos and demos is None:
            raise ValueError(
                f"demonstration_share = {config.demonstration_share} needs the imitation "
                "tuples: pass `demos` (cem.Tuples) to the iteration"
            )
        k_keep, k_add, k_updates = jax.random.split(key, 3)
        kept = jax.random.bernoulli(k_keep, config.keep_failed, success.shape) & ~success
        weights = learning_weights(active, success, kept, config.kept_failure_weight)
        fresh = tuples_fn(weights)
        buffer, filled = add_to_buffer(state.buffer, state.filled, fresh, k_add)
        replaying = filled >= config.replay_after

        def update(carry, step_key):
            params, opt_state = carry
            k_buf, k_fresh, k_loss = jax.random.split(step_key, 3)
            i_buf, buf_ok = _draw(k_buf, buffer, config.batch_size)
            i_fresh, fresh_ok = _draw(k_fresh, fresh, config.batch_size)
            # Rows [0, n_demos) are imitation tuples; of the rest, the first n_replay are
            # replayed once the buffer is full enough, the others fresh.
            row = jnp.arange(config.batch_size)
            from_buffer = replaying & (row >= n_demos) & (row < n_demos + n_replay)

            def pick(mask, a, b):  # per row: a where mask, else b
                return jnp.where(mask.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)

            rows = jax.tree.map(lambda b, f: pick(from_buffer, b[i_buf], f[i_fresh]),
                                buffer, fresh)  # fmt: skip
            row_weight = jnp.where(from_buffer, buf_ok, fresh_ok).astype(jnp.float32)
            if n_demos:
                # (a key of its own: the default's draws stay those of the runs before it)
                k_demo = jax.random.fold_in(step_key, 1)
                i_demo, demo_ok = _draw(k_demo, demos, config.batch_size)
                from_demos = row < n_demos
                rows = jax.tree.map(lambda d, r: pick(from_demos, d[i_demo], r), demos, rows)
                row_weight = jnp.where(from_demos, demo_ok.astype(jnp.float32), row_weight)
            rows, row_weight = parallel.constrain_batch((rows, row_weight), mesh)
            inputs = rows.inputs(agent.command_latents)
            loss, grads = jax.value_and_grad(loss_fn)(params, agent, inputs, rows.tokens,
                                                      row_weight, k_loss)  # fmt: skip
            updates, new_opt = optimizer.update(grads, opt_state, params)
            new_params = optax.apply_updates(params, updates)
            moved = jnp.any(row_weight > 0)
            keep = lambda new, old: jnp.where(moved, new, old)  # noqa: E731
            # The sizes of the gradient and of the step taken (Adam's step is about the rate
            # per parameter whatever the gradient's size): to compare how far tuples of
            # different sources move the policy.
            norms = (optax.tree_utils.tree_norm(grads), optax.tree_utils.tree_norm(updates))
            return (jax.tree.map(keep, new_params, params),
                    jax.tree.map(keep, new_opt, opt_state)), (loss, moved, norms)  # fmt: skip

        (params, opt_state), (losses, moved, (grad_norms, step_norms)) = jax.lax.scan(
            update, (state.params, state.opt_state),
            jax.random.split(k_updates, config.updates_per_rollout),
        )  # fmt: skip
        params, opt_state = parallel.constrain_replicated((params, opt_state), mesh)
        tau = config.ema_tau
        ema = jax.tree.map(lambda e, p: (1 - tau) * e + tau * p, state.ema, params)
        n_moved = jnp.maximum(jnp.sum(moved), 1)
        new_state = CEMState(params=params, ema=ema, opt_state=opt_state, buffer=buffer,
                             filled=filled, iteration=state.iteration + 1)  # fmt: skip
        metrics = {
            "weighted_tuples": jnp.sum(fresh.weight > 0),
            "kept_failed": jnp.sum(kept),
            "buffer": filled,
            "replaying": replaying,
            "updates": jnp.sum(moved),
            "loss": losses[-1],
            # Means over the updates that moved (0 when none did).
            "grad_norm": jnp.sum(jnp.where(moved, grad_norms, 0.0)) / n_moved,
            "update_norm": jnp.sum(jnp.where(moved, step_norms, 0.0)) / n_moved,
        }
        return new_state, metrics

    def iteration(state: CEMState, agent, key, starts, demos=None):
        k_pick, k_roll, k_learn = jax.random.split(key, 3)
        pick = jax.random.randint(k_pick, (config.n_rollouts,), 0, starts.goal.shape[0])
        batch = parallel.constrain_batch(jax.tree.map(lambda x: x[pick], starts), mesh)
        rollout_agent = agent.replace(**{role: state.ema})
        success, active, tuples_fn, roll_metrics = collect(rollout_agent, k_roll, batch)
        state, metrics = learn(state, agent, k_learn, success, active, tuples_fn, demos)
        return state, {**roll_metrics, **metrics}

    iteration.learn = learn
    iteration.collect = collect
    iteration.loss = loss_fn
    return init, iteration
