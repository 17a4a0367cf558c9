"""Employee and manager rollouts as pure `lax.scan`s over an abstract transition.

The same code runs in three worlds, chosen by the `transition` argument:
  * the true JAX env (`env_transition`): evaluation;
  * the employee world model (EWM: a validity network gating the symbolic step): the
    employee's CEM rollouts;
  * for the manager, `manager_rollout` treats one employee episode (itself run in the
    EWM) as one step: that is the manager world model (MWM) of the paper, §3.2.

Policies are callables of a PRNG key and an `AgentView` (count vectors and ids; the
callable renders and encodes them as its model needs), so the rollouts are independent of
the network code and can be tested with scripted policies.

Conventions: an employee episode stops as soon as `f_sg` holds on the *true* subgoal (for
remapped variants the agent sees another rendering), or after `max_steps` steps. A step
whose action is invalid may be retried once with a fresh sample (the paper's "one retry
per failed step"); both attempts count as env steps.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from flax import struct

from scope_jax.env import core
from scope_jax.env.types import Action, EnvState
from scope_jax.world.compiled import World


@struct.dataclass
class AgentView:
    """What a policy conditions on."""

    counts: jnp.ndarray  # [I] s_t (count vector)
    prev_counts: jnp.ndarray  # [I] s_{t-1} (the empty inventory before the first step)
    target: jnp.ndarray  # [I] the subgoal as the agent sees it (employee); zeros (manager)
    goal: jnp.ndarray  # [] goal item
    commands: jnp.ndarray  # [M] task command ids, -1 padded


# (key, view) -> (tokens [L], action)
EmployeeFn = Callable[[jax.Array, AgentView], tuple[jnp.ndarray, Action]]
# (key, prev_state, state, action, tokens) -> (next_state, valid)
TransitionFn = Callable[..., tuple[EnvState, jnp.ndarray]]


def held(state: EnvState) -> jnp.ndarray:
    """The count vector the agents see: counts of items present (a present-with-0 key
    counts 0)."""
    return jnp.where(state.present, state.counts, 0)


def f_sg(counts, subgoal) -> jnp.ndarray:
    """1 iff every item of the subgoal is held in at least that count."""
    return jnp.all(counts >= subgoal)


def env_transition(world: World, strict_commands: bool = False) -> TransitionFn:
    """The true env as a transition."""

    def transition(key, prev_state, state, action, tokens):
        del key, prev_state, tokens
        new_state, result = core.step(world, state, action, strict_commands)
        return new_state, result.valid

    return transition


@struct.dataclass
class EmployeeTrace:
    """One employee episode, step-major ([T] leading axis)."""

    view: AgentView  # what the policy saw at each step (of the attempt that was executed)
    tokens: jnp.ndarray  # [T, L] the executed action's tokens
    valid: jnp.ndarray  # [T] its validity
    retried: jnp.ndarray  # [T] the first attempt failed and a second was executed
    active: jnp.ndarray  # [T] the step was taken (before the subgoal was reached)
    reached: jnp.ndarray  # [] f_sg held at the end
    steps: jnp.ndarray  # [] env steps taken, retries included
    invalid: jnp.ndarray  # [] invalid attempts, retries included
    final_state: EnvState
    final_prev: EnvState


def employee_rollout(
    key: jax.Array,
    employee: EmployeeFn,
    transition: TransitionFn,
    state: EnvState,
    prev_state: EnvState,
    seen_subgoal,
    true_subgoal,
    max_steps: int = 8,
    retry: bool = True,
    skip_done: bool = False,
) -> EmployeeTrace:
    """The employee pursues one subgoal for at most `max_steps` steps.

    `skip_done`: steps after the subgoal is reached are skipped with `lax.cond` (a real
    saving for one unbatched episode; under vmap a cond computes both branches and was
    measured ~7x slower than computing and masking, so batched callers leave it off).
    The trace is the same either way."""

    # An employee that can encode (`employee.encode(counts) -> latent` and
    # `employee.act_encoded(key, view, (target, prev, state) latents)`, as
    # `policies.employee_fn` does) is given its inputs' latents: the subgoal is encoded
    # once per episode and each reached state once, instead of three encodings per attempt.
    encoded = hasattr(employee, "act_encoded")
    target_latent = employee.encode(seen_subgoal) if encoded else None

    def attempt(key, prev, current, latents):
        k_act, k_env = jax.random.split(key)
        view = AgentView(
            counts=held(current),
            prev_counts=held(prev),
            target=seen_subgoal,
            goal=current.task.goal,
            commands=current.task.commands,
        )
        if encoded:
            tokens, action = employee.act_encoded(k_act, view, (target_latent, *latents))
        else:
            tokens, action = employee(k_act, view)
        if encoded and hasattr(transition, "encoded"):  # the EWM reads the same latents
            next_state, valid = transition.encoded(k_env, prev, current, action, tokens, latents)
        else:
            next_state, valid = transition(k_env, prev, current, action, tokens)
        return view, tokens, next_state, valid

    # A greedy employee (`deterministic`) would retry with the very same action, so its
    # retry is the first attempt again: the same trace, half the network calls.
    deterministic = bool(getattr(employee, "deterministic", False))

    def live(prev, current, latents, key):
        k_first, k_second = jax.random.split(key)
        view, tokens, next_state, valid = attempt(k_first, prev, current, latents)
        if retry and not deterministic:
            view2, tokens2, next2, valid2 = attempt(k_second, prev, current, latents)
            again = ~valid
            pick = lambda a, b: jnp.where(again, b, a)  # noqa: E731
            view = jax.tree.map(pick, view, view2)
            tokens = pick(tokens, tokens2)
            next_state = jax.tree.map(pick, next_state, next2)
            valid = pick(valid, valid2)
        else:
            again = ~valid if retry else jnp.bool_(False)
        return view, tokens, next_state, valid, again

    def idle(prev, current, latents, key):
        # After the subgoal is reached nothing is computed (a real skip for one game; a
        # select under vmap): the outputs of an inactive step are zeros / False.
        shapes = jax.eval_shape(live, prev, current, latents, key)
        view = AgentView(counts=held(current), prev_counts=held(prev), target=seen_subgoal,
                         goal=current.task.goal, commands=current.task.commands)  # fmt: skip
        tokens = jnp.zeros(shapes[1].shape, shapes[1].dtype)
        return view, tokens, current, jnp.bool_(False), jnp.bool_(False)

    def body(carry, key):
        prev, current, latents, done, steps, invalid = carry
        if skip_done:
            view, tokens, next_state, valid, again = jax.lax.cond(
                done, idle, live, prev, current, latents, key
            )  # fmt: skip
        else:
            view, tokens, next_state, valid, again = live(prev, current, latents, key)
        active = ~done
        valid = valid & active
        again = again & active
        tokens = jnp.where(active, tokens, 0)
        attempts = 1 + again.astype(jnp.int32)
        failures = again.astype(jnp.int32) + (active & ~valid).astype(jnp.int32)
        keep = lambda new, old: jnp.where(active, new, old)  # noqa: E731
        # s_{t-1} is the state one step ago, whether or not that step's action was valid
        # (as in the dataset's two-state context).
        new_prev = jax.tree.map(keep, current, prev)
        new_current = jax.tree.map(keep, next_state, current)
        if encoded:  # the step's new state is encoded once; the old one becomes s_{t-1}
            prev_latent, current_latent = latents
            latents = (keep(current_latent, prev_latent),
                       keep(employee.encode(held(new_current)), current_latent))  # fmt: skip
        reached = f_sg(held(new_current), true_subgoal)
        carry = (
            new_prev,
            new_current,
            latents,
            done | reached,
            steps + jnp.where(active, attempts, 0),
            invalid + jnp.where(active, failures, 0),
        )
        return carry, (view, tokens, valid, again, active)

    already = f_sg(held(state), true_subgoal)
    latents = (employee.encode(held(prev_state)), employee.encode(held(state))) if encoded else ()
    init = (prev_state, state, latents, already, jnp.int32(0), jnp.int32(0))
    (prev, final, _, done, steps, invalid), (views, tokens, valid, retried, active) = jax.lax.scan(
        body, init, jax.random.split(key, max_steps)
    )
    return EmployeeTrace(
        view=views,
        tokens=tokens,
        valid=valid,
        retried=retried,
        active=active,
        reached=done,
        steps=steps,
        invalid=invalid,
        final_state=final,
        final_prev=prev,
    )


# (key, view) -> (tokens [L], seen subgoal counts [I], true subgoal counts [I], ok)
ManagerFn = Callable[
    [jax.Array, AgentView], tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray, jnp.ndarray]
]


@struct.dataclass
class ManagerTrace:
    view: AgentView  # [S, ...] what the manager saw before each proposal
    tokens: jnp.ndarray  # [S, L] proposed subgoal tokens
    ok: jnp.ndarray  # [S] the proposal parsed to a subgoal
    reached: jnp.ndarray  # [S] the employee reached it
    active: jnp.ndarray  # [S] the proposal was made (goal not yet held)
    success: jnp.ndarray  # [] the goal item is held at the end
    subgoals: jnp.ndarray  # [] proposals made
    steps: jnp.ndarray  # [] env steps, all employee episodes together
    invalid: jnp.ndarray  # [] invalid actions, retries included
    final_state: EnvState
    # The employee's episode under each proposal ([S, T, ...]), for traces and replays.
    employee_tokens: jnp.ndarray  # [S, T, L] executed action tokens
    employee_valid: jnp.ndarray  # [S, T]
    employee_retried: jnp.ndarray  # [S, T] a first attempt failed before this one
    employee_active: jnp.ndarray  # [S, T] the step was taken


def manager_rollout(
    key: jax.Array,
    manager: ManagerFn,
    employee: EmployeeFn,
    transition: TransitionFn,
    state: EnvState,
    budget: int = 10,
    employee_steps: int = 8,
    retry: bool = True,
    skip_done: bool = False,
    proposals: jnp.ndarray | None = None,
) -> ManagerTrace:
    """Manager proposes, employee acts, until the goal item is held or `budget` subgoals
    have been proposed. With the true env as `transition` this is the hierarchical
    evaluation; with the EWM it is a rollout in the manager world model.  `skip_done`: as in
    `employee_rollout`, for one unbatched game.

    `proposals` ([budget, I], optional): a fixed subgoal sequence (the paper's "without
    manager RL" row); proposal k is passed to `manager(key, view, proposals[k])`, which
    then only renders it (`policies.fixed_sequence_manager`)."""
    goal = state.task.goal
    scripted = proposals is not None
    if not scripted:
        proposals = jnp.zeros((budget, 0), jnp.int32)

    def body(carry, step_input):
        key, fixed = step_input
        prev, current, done, steps, invalid = carry
        k_manager, k_employee = jax.random.split(key)
        view = AgentView(
            counts=held(current),
            prev_counts=held(prev),
            target=jnp.zeros_like(current.counts),
            goal=goal,
            commands=current.task.commands,
        )

        def live(view, current, prev):
            if scripted:
                tokens, seen, true, ok = manager(k_manager, view, fixed)
            else:
                tokens, seen, true, ok = manager(k_manager, view)
            trace = employee_rollout(
                k_employee, employee, transition, current, prev, seen, true,
                employee_steps, retry, skip_done,
            )  # fmt: skip
            return tokens, ok, trace

        def idle(view, current, prev):
            # The goal is held: no proposal, no employee episode (skipped for one game).
            shapes = jax.eval_shape(live, view, current, prev)
            return jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)

        if skip_done:
            tokens, ok, trace = jax.lax.cond(done, idle, live, view, current, prev)
        else:
            tokens, ok, trace = live(view, current, prev)
        active = ~done
        ok = ok & active
        tokens = jnp.where(active, tokens, 0)
        run = active & ok
        keep = lambda new, old: jnp.where(run, new, old)  # noqa: E731
        new_current = jax.tree.map(keep, trace.final_state, current)
        new_prev = jax.tree.map(keep, trace.final_prev, prev)
        reached = run & trace.reached
        holds_goal = held(new_current)[goal] > 0
        carry = (
            new_prev,
            new_current,
            done | holds_goal,
            steps + jnp.where(run, trace.steps, 0),
            invalid + jnp.where(run, trace.invalid, 0),
        )
        steps_taken = trace.active & run
        episode = (trace.tokens, trace.valid, trace.retried & steps_taken, steps_taken)
        return carry, (view, tokens, ok, reached, active, episode)

    start_done = held(state)[goal] > 0
    init = (state, state, start_done, jnp.int32(0), jnp.int32(0))
    (_, final, done, steps, invalid), outputs = jax.lax.scan(
        body, init, (jax.random.split(key, budget), proposals[:budget])
    )
    views, tokens, ok, reached, active, episode = outputs
    return ManagerTrace(
        view=views,
        tokens=tokens,
        ok=ok,
        reached=reached,
        active=active,
        success=done,
        subgoals=active.sum().astype(jnp.int32),
        steps=steps,
        invalid=invalid,
        final_state=final,
        employee_tokens=episode[0],
        employee_valid=episode[1],
        employee_retried=episode[2],
        employee_active=episode[3],
    )
