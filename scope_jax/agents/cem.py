"""The employee's CEM iteration in the EWM as one jitted function (paper §3.1).

One call: sample `n_rollouts` starts from Φ0 -> roll the employee out in the EWM for at
most `max_steps` steps (`lax.scan`, batched by `vmap`) -> weight every (s, a) of a
trajectory that reached its subgoal by 1/|traj| -> `grad_steps` optax updates of the
weighted NLL (skipped when nothing succeeded). Tokens -> encoder -> policy -> decode ->
JAX parse -> EWM validity -> count-vector update -> f_sg all happen inside it, so the
whole iteration is one XLA program.

The loss is the paper's: -(1/|T_s|) sum_k w_k log pi(a_k | s_k, g_k, I_k), |T_s| the
number of weighted tuples. Only the employee's parameters move; the autoencoder and EWM
are frozen. The appendix's refinements (replay buffer, EMA, exploration, kept failures)
are not in this core yet.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct

from scope_jax.agents import policies, rollout
from scope_jax.env import core
from scope_jax.env.types import Task
from scope_jax.models.policy import is_shared_text_io
from scope_jax.text.tokenizer import Tables
from scope_jax.world.compiled import World


@dataclasses.dataclass(frozen=True)
class EmployeeCEMConfig:
    n_rollouts: int = 256  # N_e, the paper's employee batch
    max_steps: int = 8  # rollout length
    grad_steps: int = 1  # optax updates per iteration
    retry: bool = True  # one retry per failed step
    learning_rate: float = 1e-4


@struct.dataclass
class Starts:
    """Φ0-like starts, leading axis N: the two states, the subgoal (seen / true), task."""

    prev_counts: jnp.ndarray  # [N, I]
    counts: jnp.ndarray  # [N, I]
    seen: jnp.ndarray  # [N, I] the subgoal as the employee sees it
    true: jnp.ndarray  # [N, I] the subgoal completion is checked on
    goal: jnp.ndarray  # [N]
    commands: jnp.ndarray  # [N, M]


def employee_optimizer(config: EmployeeCEMConfig, policy_config):
    """Adam on the employee's own parameters (the decoder's shared text I/O is frozen)."""

    def labels(params):
        flat = jax.tree_util.tree_flatten_with_path(params)[0]
        names = [tuple(getattr(k, "key", str(k)) for k in path) for path, _ in flat]
        frozen = [policy_config.share_text_io and is_shared_text_io(n) for n in names]
        treedef = jax.tree_util.tree_structure(params)
        return jax.tree_util.tree_unflatten(treedef, ["frozen" if f else "train" for f in frozen])

    return optax.multi_transform(
        {"train": optax.adam(config.learning_rate), "frozen": optax.set_to_zero()}, labels
    )


def episode(models, world: World, tables: Tables, config: EmployeeCEMConfig, params, key, start):
    """One employee episode in the EWM from one start (a `Starts` row)."""
    n_commands = jnp.sum(start.commands >= 0).astype(jnp.int32)
    task = Task(goal=start.goal, commands=start.commands, n_commands=n_commands)
    state = core.state_from_counts(world, task, start.counts)
    prev = core.state_from_counts(world, task, start.prev_counts)
    return rollout.employee_rollout(
        key,
        policies.employee_fn(models, params, tables),
        policies.ewm_transition(models, params, world, tables),
        state, prev, start.seen, start.true, config.max_steps, config.retry,
    )  # fmt: skip


def rollouts(models, world: World, tables: Tables, config: EmployeeCEMConfig, params, key, batch):
    """Employee episodes from a batch of starts ([B] leading axis), keys split from `key`."""
    keys = jax.random.split(key, batch.goal.shape[0])
    return jax.vmap(lambda k, b: episode(models, world, tables, config, params, k, b))(keys, batch)


def trajectory_weights(traces) -> jnp.ndarray:
    """[B, T]: 1/|traj| on every step of a trajectory that reached its subgoal, else 0."""
    length = traces.active.sum(1)
    per_trajectory = jnp.where(traces.reached & (length > 0), 1.0 / jnp.maximum(length, 1), 0.0)
    return traces.active * per_trajectory[:, None]


def make_employee_iteration(models, world: World, tables: Tables, config: EmployeeCEMConfig):
    """`iteration(params, opt_state, key, starts) -> (params, opt_state, metrics)`, pure and
    jittable; `opt_state` comes from `employee_optimizer(config, ...).init(params.employee)`."""
    optimizer = employee_optimizer(config, models.employee.config)

    def loss_fn(employee_params, inputs, tokens, weights, key):
        logp = models.employee.forward(employee_params, key, inputs, tokens, train=True)["log_prob"]
        n_tuples = jnp.maximum(jnp.sum(weights > 0), 1)
        return -jnp.sum(weights * logp) / n_tuples

    def train_on_traces(params, opt_state, key, traces):
        """`grad_steps` updates of the weighted NLL on the traces' successful steps."""
        weights = trajectory_weights(traces)
        flat = lambda x: x.reshape((-1,) + x.shape[2:])  # noqa: E731
        views = jax.tree.map(flat, traces.view)
        tokens = flat(traces.tokens)
        w = flat(weights)
        inputs = jax.lax.stop_gradient(
            jax.vmap(lambda v: policies.employee_inputs(models, params, tables, v))(views)
        )
        succeeded = jnp.any(w > 0)

        def update(carry, step_key):
            employee_params, opt_state = carry
            loss, grads = jax.value_and_grad(loss_fn)(employee_params, inputs, tokens, w, step_key)
            updates, new_opt = optimizer.update(grads, opt_state, employee_params)
            new_params = optax.apply_updates(employee_params, updates)
            keep = lambda new, old: jnp.where(succeeded, new, old)  # noqa: E731
            return (jax.tree.map(keep, new_params, employee_params),
                    jax.tree.map(keep, new_opt, opt_state)), loss  # fmt: skip

        (employee_params, opt_state), losses = jax.lax.scan(
            update, (params.employee, opt_state), jax.random.split(key, config.grad_steps)
        )
        metrics = {
            "weighted_tuples": jnp.sum(w > 0),
            "updated": succeeded,
            "loss": losses[-1],
        }
        return params.replace(employee=employee_params), opt_state, metrics

    def iteration(params, opt_state, key, starts: Starts):
        k_pick, k_roll, k_train = jax.random.split(key, 3)
        pick = jax.random.randint(k_pick, (config.n_rollouts,), 0, starts.goal.shape[0])
        batch = jax.tree.map(lambda x: x[pick], starts)
        traces = rollouts(models, world, tables, config, params, k_roll, batch)
        params, opt_state, metrics = train_on_traces(params, opt_state, k_train, traces)
        metrics |= {
            "subgoal_success": jnp.mean(traces.reached),
            "mean_steps": jnp.mean(traces.steps),
            "invalid_rate": jnp.sum(traces.invalid) / jnp.maximum(jnp.sum(traces.steps), 1),
        }
        return params, opt_state, metrics

    iteration.train_on_traces = train_on_traces
    return iteration, optimizer
