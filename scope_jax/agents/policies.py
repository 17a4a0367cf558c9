"""The networks wired into the rollouts' callables: text in, text out, in JAX.

`Models` holds the static model wrappers (configs); `AgentParams` the arrays (every
network's parameters plus the frozen autoencoder's latents of every command, computed
once). From them:

* `employee_fn`: view -> render s_t, s_{t-1}, the subgoal -> encode -> policy -> action
  tokens -> JAX parse -> structured action;
* `manager_fn`: view -> ... -> subgoal tokens -> JAX parse to a count vector (what the
  employee sees) and, through an optional item remapping, the true subgoal;
* `ewm_transition`: the employee world model: the validity network gates the symbolic
  step (count vectors, crafts restricted to the task's commands as in the paper's world
  model); an unparseable action is invalid without the network.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from scope_jax.agents.rollout import AgentView, Employee, Manager, Transition, held
from scope_jax.env import core
from scope_jax.env.types import ActionKind
from scope_jax.models.autoencoder import Autoencoder
from scope_jax.models.config import ModelsConfig
from scope_jax.models.ewm import EWM, EWMInputs
from scope_jax.models.policy import Policy, PolicyInputs
from scope_jax.text.parse import parse_action, parse_counts
from scope_jax.text.render import render_command, render_counts, render_goal
from scope_jax.text.tokenizer import Tables
from scope_jax.world.compiled import World


@dataclasses.dataclass(frozen=True)
class Models:
    """Static: the four model wrappers of a preset (hashable, a jit static)."""

    autoencoder: Autoencoder
    ewm: EWM
    employee: Policy
    manager: Policy

    @classmethod
    def from_config(cls, config: ModelsConfig) -> Models:
        return cls(
            Autoencoder(config.autoencoder),
            EWM(config.ewm),
            Policy(config.employee),
            Policy(config.manager),
        )

    @property
    def length(self) -> int:
        return self.autoencoder.config.max_len

    @property
    def max_commands(self) -> int:
        return self.employee.config.max_commands


@struct.dataclass
class AgentParams:
    autoencoder: dict
    ewm: dict
    employee: dict
    manager: dict
    command_latents: jnp.ndarray  # [C, d] the frozen autoencoder's latent of each command


def init_params(models: Models, key: jax.Array, tables: Tables) -> AgentParams:
    keys = jax.random.split(key, 4)
    ae = models.autoencoder.init(keys[0])
    return AgentParams(
        autoencoder=ae,
        ewm=models.ewm.init(keys[1]),
        employee=models.employee.init(keys[2]),
        manager=models.manager.init(keys[3]),
        command_latents=command_latents(models, ae, tables),
    )


def command_latents(models: Models, autoencoder_params, tables: Tables) -> jnp.ndarray:
    n = tables.command_tokens.shape[0]
    tokens = jax.vmap(lambda c: render_command(tables, c, models.length))(jnp.arange(n))
    return models.autoencoder.encode(autoencoder_params, tokens)


def task_command_latents(models: Models, params: AgentParams, commands):
    """[M] command ids (-1 padded) -> ([max_commands, d] latents, mask)."""
    width = models.max_commands
    ids = jnp.full(width, -1, jnp.int32).at[: commands.shape[0]].set(commands[:width])
    mask = ids >= 0
    latents = jnp.where(mask[:, None], params.command_latents[jnp.maximum(ids, 0)], 0.0)
    return latents, mask


def encode_counts(models: Models, params: AgentParams, tables: Tables, counts):
    tokens = render_counts(tables, counts, models.length)
    return models.autoencoder.encode(params.autoencoder, tokens)


def encode_tokens(models: Models, params: AgentParams, tokens):
    return models.autoencoder.encode(params.autoencoder, tokens)


def employee_inputs(models: Models, params: AgentParams, tables: Tables, view: AgentView):
    commands, mask = task_command_latents(models, params, view.commands)
    return PolicyInputs(
        commands=commands,
        command_mask=mask,
        goal=encode_counts(models, params, tables, view.target),
        state_prev=encode_counts(models, params, tables, view.prev_counts),
        state=encode_counts(models, params, tables, view.counts),
    )


def manager_inputs(models: Models, params: AgentParams, tables: Tables, view: AgentView):
    commands, mask = task_command_latents(models, params, view.commands)
    goal_tokens = render_goal(tables, view.goal, models.length)
    return PolicyInputs(
        commands=commands,
        command_mask=mask,
        goal=encode_tokens(models, params, goal_tokens),
        state_prev=encode_counts(models, params, tables, view.prev_counts),
        state=encode_counts(models, params, tables, view.counts),
    )


def _decode(policy, policy_params, key, inputs, greedy: bool):
    if greedy:
        return policy.greedy(policy_params, inputs)
    return policy.sample(policy_params, key, inputs)


def employee_fn(models: Models, params: AgentParams, tables: Tables,
                greedy: bool = False) -> Employee:  # fmt: skip
    """The employee as a `rollout.Employee`: `act(key, view) -> (tokens, action)`, with the
    rollouts' fast path: `encode` (counts -> latent) and `act_encoded(key, view, (subgoal,
    s_prev, s) latents)`, the same policy given its inputs' latents (`rollout.
    employee_rollout` caches them). A greedy one carries its sampling twin as `sampler`
    (for a sampled retry)."""

    def act_encoded(key, view: AgentView, latents):
        commands, mask = task_command_latents(models, params, view.commands)
        goal, state_prev, state = latents
        inputs = PolicyInputs(commands=commands, command_mask=mask, goal=goal,
                              state_prev=state_prev, state=state)  # fmt: skip
        tokens = _decode(models.employee, params.employee, key, inputs, greedy)
        return tokens, parse_action(tables, tokens)

    def encode(counts):
        return encode_counts(models, params, tables, counts)

    def act(key, view: AgentView):
        latents = (encode(view.target), encode(view.prev_counts), encode(view.counts))
        return act_encoded(key, view, latents)

    # Greedy: the key is unused, so a retry would repeat the action.
    sampler = employee_fn(models, params, tables, greedy=False) if greedy else None
    return Employee(act, encode, act_encoded, deterministic=greedy, sampler=sampler)


def manager_fn(
    models: Models,
    params: AgentParams,
    tables: Tables,
    greedy: bool = False,
    shown_to_true=None,
) -> Manager:
    """The manager as a `rollout.Manager`. `shown_to_true` ([I] int32, optional): the true
    item of each item name the agents see, for the remapped-names variants (completion is
    checked on the true subgoal). A greedy one carries its sampling twin as `sampler`."""

    def propose(key, view: AgentView):
        inputs = manager_inputs(models, params, tables, view)
        tokens = _decode(models.manager, params.manager, key, inputs, greedy)
        seen, ok = parse_counts(tables, tokens)
        ok = ok & jnp.any(seen > 0)
        if shown_to_true is None:
            true = seen
        else:
            true = jnp.zeros_like(seen).at[shown_to_true].add(seen)
        return tokens, seen, true, ok

    sampler = manager_fn(models, params, tables, False, shown_to_true) if greedy else None
    return Manager(propose, deterministic=greedy, sampler=sampler)


def fixed_sequence_manager(models: Models, tables: Tables):
    """The manager of a fixed subgoal sequence (`rollout.manager_rollout(proposals=...)`):
    it proposes the given subgoal whatever it sees, rendered as text for the trace."""

    def propose(key, view: AgentView, fixed):
        del key, view
        tokens = render_counts(tables, fixed, models.length)
        return tokens, fixed, fixed, jnp.any(fixed > 0)

    return Manager(propose, deterministic=True)


def next_demonstration_row(counts, sequence, n, goal):
    """The row of `sequence` ([S, I] true subgoal counts, the first `n` real) after the
    last one `counts` [I] satisfies (f_sg: every named item held in at least its count):
    0 when none is, `n` (meaning {goal: 1}) after the last. Not "the first unsatisfied
    row": the llm subgoals are totals, and a later craft consumes what an earlier subgoal
    got (the planks use up the logs), so an earlier row is unsatisfied again once the plan
    moved past it, as in the demonstration itself."""
    named = sequence > 0
    rows = jnp.arange(sequence.shape[0])
    satisfied = jnp.all(~named | (counts[None, :] >= sequence), axis=1) & (rows < n)
    return jnp.max(jnp.where(satisfied, rows, -1)) + 1


def demonstration_manager(models: Models, tables: Tables, seen, true, n, goal) -> Manager:
    """The demonstration-subgoal oracle of one game: at every proposal it names the game's
    own demonstration subgoal after the last one the inventory satisfies
    (`next_demonstration_row`), {goal: 1} after the last. `seen` / `true` ([S, I]): the
    rows as the employee sees them and as completion checks them (the same but under a
    remapping). What the imitation manager is trained to say, made perfect."""
    goal_row = jnp.zeros(true.shape[-1], true.dtype).at[goal].set(1)

    def propose(key, view: AgentView):
        del key
        row = next_demonstration_row(view.counts, true, n, goal)
        last = jnp.clip(row, 0, true.shape[0] - 1)
        shown = jnp.where(row < n, seen[last], goal_row)
        checked = jnp.where(row < n, true[last], goal_row)
        return render_counts(tables, shown, models.length), shown, checked, jnp.bool_(True)

    return Manager(propose, deterministic=True)


def ewm_transition(
    models: Models,
    params: AgentParams,
    world: World,
    tables: Tables,
    threshold: float = 0.0,
    valid_if_applied: bool = False,
) -> Transition:
    """The EWM as a `rollout.Transition`; its `step_encoded(..., (s_prev, s) latents)` is
    the same given the states' latents (the employee's, cached by `rollout.
    employee_rollout`).

    The network accepts an action when its logit exceeds `threshold` (0: probability 1/2;
    `models.ewm.calibrate_threshold` picks one on held-out labelled transitions). An
    accepted action is applied only where the strict symbolic step allows it. By default
    `valid` is the network's acceptance alone, so an accepted but inapplicable action
    leaves the state unchanged and is not retried; `valid_if_applied` reports it invalid
    (valid = accepted and applied), so it counts as a failure and is retried."""

    def encoded(key, prev_state, state, action, tokens, latents):
        del key, prev_state
        commands, mask = task_command_latents(models, params, state.task.commands)
        state_prev, state_latent = latents
        inputs = EWMInputs(
            commands=commands,
            command_mask=mask,
            state_prev=state_prev,
            state=state_latent,
            action=encode_tokens(models, params, tokens),
        )
        predicted = models.ewm.logit(params.ewm, inputs) > threshold
        parseable = (action.kind == ActionKind.GET) | (action.kind == ActionKind.CRAFT)
        valid = predicted & parseable
        next_state, result = core.step(world, state, action, strict_commands=True)
        # Accepted but not applicable by the symbolic rules: the state stays as it was.
        apply = valid & result.valid
        next_state = jax.tree.map(lambda n, o: jnp.where(apply, n, o), next_state, state)
        return next_state, apply if valid_if_applied else valid

    def transition(key, prev_state, state, action, tokens):
        latents = (encode_counts(models, params, tables, held(prev_state)),
                   encode_counts(models, params, tables, held(state)))  # fmt: skip
        return encoded(key, prev_state, state, action, tokens, latents)

    return Transition(transition, encoded)
