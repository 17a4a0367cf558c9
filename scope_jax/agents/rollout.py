"""Employee and manager rollouts as pure `lax.scan`s over an abstract transition.

The same code runs in three worlds, chosen by the `transition` argument:
  * the true JAX env (`env_transition`): evaluation;
  * the employee world model (EWM: a validity network gating the symbolic step): the
    employee's CEM rollouts;
  * for the manager, `manager_rollout` treats one employee episode (itself run in the
    EWM) as one step: that is the manager world model (MWM) of the paper, §3.2.

Policies are callables of a PRNG key and an `AgentView` (count vectors and ids; the
callable renders and encodes them as its model needs), so the rollouts are independent of
the network code and can be tested with scripted policies. Their contracts are the small
dataclasses `Employee`, `Manager` and `Transition` below: a plain callable is the contract
with only its required member, and the optional members (the cached-latent path, the
sampling twin of a greedy policy) are declared fields, never probed for.

Conventions: an employee episode stops as soon as `f_sg` holds on the *true* subgoal (for
remapped variants the agent sees another rendering), or after `max_steps` steps. A step
whose action is invalid may be retried once with a fresh sample (the paper's "one retry
per failed step"); both attempts count as env steps.

Options that move these rollouts towards the paper's method (each off by default, which
keeps the numbers they gave before the option existed):
  * `sampled_retry`: a greedy employee's retry is drawn from its sampling twin (by
    default a greedy retry is taken to repeat the first attempt, so it is not computed);
  * `resample_proposals` (manager): a proposal that is unparseable or already held is
    replaced once by a sample (from the sampling twin of a greedy manager);
  * `revert_unreached` (manager): an employee episode that does not reach its subgoal
    leaves the state as it was before it, the MWM's "otherwise, the initial state is
    returned"; the true-env evaluation keeps the real state the episode reached;
  * `prev_state` (manager): the state before the first one, for starts taken from the
    middle of a demonstration (default: the start state itself).
"""

from __future__ import annotations

import dataclasses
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


@dataclasses.dataclass(frozen=True)
class Employee:
    """An employee policy: `act(key, view) -> (tokens [L], action)`.

    `encode(counts) -> latent` and `act_encoded(key, view, (subgoal, s_prev, s) latents)`
    are the cached-latent path (both or neither): given them, `employee_rollout` encodes
    the subgoal once per episode and each reached state once, instead of three encodings
    per attempt. `deterministic`: `act` ignores its key (greedy decoding), so a retry
    would repeat the action. `sampler`: the same policy decoding by sampling, for the
    sampled retry of a deterministic one (`employee_rollout(sampled_retry=True)`)."""

    act: EmployeeFn
    encode: Callable | None = None
    act_encoded: Callable | None = None
    deterministic: bool = False
    sampler: Employee | None = None

    def __post_init__(self):
        if (self.encode is None) != (self.act_encoded is None):
            raise ValueError("Employee: give both encode and act_encoded, or neither")

    @property
    def cached(self) -> bool:
        return self.act_encoded is not None

    def __call__(self, key, view):
        return self.act(key, view)


@dataclasses.dataclass(frozen=True)
class Manager:
    """A manager policy: `propose(key, view) -> (tokens [L], seen [I], true [I], ok)`, or
    `propose(key, view, fixed)` for a fixed proposal sequence (`manager_rollout(proposals=
    ...)`). `seen` is the subgoal as the employee sees it, `true` the one completion is
    checked on, `ok` that the proposal parsed to a subgoal. `deterministic` and `sampler`
    as for `Employee` (the resampling of `manager_rollout(resample_proposals=True)`)."""

    propose: Callable
    deterministic: bool = False
    sampler: Manager | None = None

    def __call__(self, *args):
        return self.propose(*args)


@dataclasses.dataclass(frozen=True)
class Transition:
    """A world: `step(key, prev_state, state, action, tokens) -> (next_state, valid)`.

    `step_encoded(key, prev_state, state, action, tokens, (s_prev, s) latents)`, optional,
    is the same step given the states' latents: a cached employee's (`Employee.encode`),
    so a world model that reads latents (the EWM) reuses them. It must use the same
    encoder as the employees it is run with."""

    step: TransitionFn
    step_encoded: Callable | None = None

    def __call__(self, key, prev_state, state, action, tokens):
        return self.step(key, prev_state, state, action, tokens)


def _contract(value, kind, field: str):
    """`value` as the contract dataclass `kind`: itself, or a plain callable wrapped."""
    if isinstance(value, kind):
        return value
    if callable(value):
        return kind(value)
    raise TypeError(f"{kind.__name__.lower()}: expected a {kind.__name__} or a callable "
                    f"({field}), got {type(value).__name__}")  # fmt: skip


def as_employee(employee) -> Employee:
    return _contract(employee, Employee, "act(key, view)")


def as_manager(manager) -> Manager:
    return _contract(manager, Manager, "propose(key, view)")


def as_transition(transition) -> Transition:
    return _contract(transition, Transition, "step(key, prev_state, state, action, tokens)")


def held(state: EnvState) -> jnp.ndarray:
    """The count vector the agents see: counts of items present (a present-with-0 key
    counts 0)."""
    return jnp.where(state.present, state.counts, 0)


def f_sg(counts, subgoal) -> jnp.ndarray:
    """1 iff every item of the subgoal is held in at least that count."""
    return jnp.all(counts >= subgoal)


def env_transition(world: World, strict_commands: bool = False) -> Transition:
    """The true env as a transition."""

    def transition(key, prev_state, state, action, tokens):
        del key, prev_state, tokens
        new_state, result = core.step(world, state, action, strict_commands)
        return new_state, result.valid

    return Transition(transition)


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
    employee: Employee | EmployeeFn,
    transition: Transition | TransitionFn,
    state: EnvState,
    prev_state: EnvState,
    seen_subgoal,
    true_subgoal,
    max_steps: int = 8,
    retry: bool = True,
    skip_done: bool = False,
    *,
    sampled_retry: bool = False,
) -> EmployeeTrace:
    """The employee pursues one subgoal for at most `max_steps` steps.

    `skip_done`: steps after the subgoal is reached are skipped with `lax.cond` (a real
    saving for one unbatched episode; under vmap a cond computes both branches and was
    measured ~7x slower than computing and masking, so batched callers leave it off).
    The trace is the same either way.

    `sampled_retry`: a deterministic (greedy) employee's retry is drawn from its
    `sampler`, so it can differ from the failed first attempt. Off, a greedy retry is
    taken to repeat the first attempt: it counts as an env step but is not computed."""
    employee = as_employee(employee)
    transition = as_transition(transition)
    # A cached employee is given its inputs' latents: the subgoal is encoded once per
    # episode and each reached state once, instead of three encodings per attempt.
    encoded = employee.cached
    target_latent = employee.encode(seen_subgoal) if encoded else None
    if retry and employee.deterministic and sampled_retry:
        if employee.sampler is None:
            raise ValueError("sampled_retry: the deterministic employee has no sampler "
                             "(Employee.sampler) to draw its retry from")  # fmt: skip
        second = employee.sampler
    elif retry and not employee.deterministic:
        second = employee
    else:
        # A greedy employee would retry with the very same action, so its retry is the
        # first attempt again: the same trace, half the network calls.
        second = None

    def attempt(policy: Employee, key, prev, current, latents):
        k_act, k_env = jax.random.split(key)
        view = AgentView(
            counts=held(current),
            prev_counts=held(prev),
            target=seen_subgoal,
            goal=current.task.goal,
            commands=current.task.commands,
        )
        if encoded and policy.cached:
            tokens, action = policy.act_encoded(k_act, view, (target_latent, *latents))
        else:
            tokens, action = policy(k_act, view)
        if encoded and transition.step_encoded is not None:  # the EWM reads the same latents
            next_state, valid = transition.step_encoded(k_env, prev, current, action, tokens,
                                                        latents)  # fmt: skip
        else:
            next_state, valid = transition(k_env, prev, current, action, tokens)
        return view, tokens, next_state, valid

    def live(prev, current, latents, key):
        k_first, k_second = jax.random.split(key)
        view, tokens, next_state, valid = attempt(employee, k_first, prev, current, latents)
        if second is not None:
            view2, tokens2, next2, valid2 = attempt(second, k_second, prev, current, latents)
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
    seen: jnp.ndarray  # [S, I] the (final) proposal as the employee saw it
    true: jnp.ndarray  # [S, I] the subgoal its completion was checked on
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
    already_held: jnp.ndarray  # [S] the (final) proposal parsed and was held when made
    resampled: jnp.ndarray  # [S] the first proposal was bad and a second was drawn


def manager_rollout(
    key: jax.Array,
    manager: Manager | ManagerFn,
    employee: Employee | EmployeeFn,
    transition: Transition | TransitionFn,
    state: EnvState,
    budget: int = 10,
    employee_steps: int = 8,
    retry: bool = True,
    skip_done: bool = False,
    proposals: jnp.ndarray | None = None,
    *,
    sampled_retry: bool = False,
    resample_proposals: bool = False,
    revert_unreached: bool = False,
    prev_state: EnvState | None = None,
    resample_repeats: bool = False,
) -> ManagerTrace:
    """Manager proposes, employee acts, until the goal item is held or `budget` subgoals
    have been proposed. With the true env as `transition` this is the hierarchical
    evaluation; with the EWM it is a rollout in the manager world model.  `skip_done`: as in
    `employee_rollout`, for one unbatched game.

    `proposals` ([budget, I], optional): a fixed subgoal sequence (the paper's "without
    manager RL" row); proposal k is passed to `manager(key, view, proposals[k])`, which
    then only renders it (`policies.fixed_sequence_manager`).

    `sampled_retry`: passed to each employee episode. `resample_proposals`: a proposal
    that is unparseable or whose true subgoal is already held is replaced by one drawn
    afresh (from `manager.sampler` when the manager is deterministic); the replacement is
    kept whatever it is. `resample_repeats`: likewise for a proposal whose true subgoal is
    the one the previous episode failed to reach while leaving the inventory as it was (a
    greedy manager shown the same view proposes the same subgoal again, to the end of the
    budget). `revert_unreached`: an episode that does not reach its subgoal
    returns the state it started from (the MWM); its env steps still count. `prev_state`:
    the state before `state` (default `state`), what the first view shows as s_{t-1}."""
    manager = as_manager(manager)
    goal = state.task.goal
    scripted = proposals is not None
    if not scripted:
        proposals = jnp.zeros((budget, 0), jnp.int32)
    redraw = resample_proposals or resample_repeats
    if redraw:
        option = "resample_proposals" if resample_proposals else "resample_repeats"
        if scripted:
            raise ValueError(f"{option}: a fixed proposal sequence cannot be resampled")
        resampler = manager.sampler if manager.deterministic else manager
        if resampler is None:
            raise ValueError(f"{option}: the deterministic manager has no sampler "
                             "(Manager.sampler) to draw a second proposal from")  # fmt: skip

    def body(carry, step_input):
        key, fixed = step_input
        prev, current, done, steps, invalid, stuck = carry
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
            if redraw:
                bad = jnp.bool_(False)
                if resample_proposals:
                    bad = ~ok | f_sg(held(current), true)
                if resample_repeats:  # `stuck`: -1 where the last episode did not stall
                    bad = bad | (ok & jnp.all(true == stuck))
                # A key of its own, so the first proposal's draw is the default's.
                again = resampler(jax.random.fold_in(k_manager, 1), view)
                pick = lambda a, b: jnp.where(bad, b, a)  # noqa: E731
                first = (tokens, seen, true, ok)
                tokens, seen, true, ok = (pick(x, y) for x, y in zip(first, again, strict=True))
            else:
                bad = jnp.bool_(False)
            trace = employee_rollout(
                k_employee, employee, transition, current, prev, seen, true,
                employee_steps, retry, skip_done, sampled_retry=sampled_retry,
            )  # fmt: skip
            return tokens, ok, ok & f_sg(held(current), true), bad, seen, true, trace

        def idle(view, current, prev):
            # The goal is held: no proposal, no employee episode (skipped for one game).
            shapes = jax.eval_shape(live, view, current, prev)
            return jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)

        if skip_done:
            tokens, ok, already, bad, seen, true, trace = jax.lax.cond(
                done, idle, live, view, current, prev)  # fmt: skip
        else:
            tokens, ok, already, bad, seen, true, trace = live(view, current, prev)
        active = ~done
        ok = ok & active
        tokens = jnp.where(active, tokens, 0)
        executed = active & ok  # the employee ran an episode for the proposal
        run = executed & trace.reached if revert_unreached else executed
        keep = lambda new, old: jnp.where(run, new, old)  # noqa: E731
        new_current = jax.tree.map(keep, trace.final_state, current)
        new_prev = jax.tree.map(keep, trace.final_prev, prev)
        reached = executed & trace.reached
        holds_goal = held(new_current)[goal] > 0
        if resample_repeats:  # only then is the stalled subgoal read: skip it otherwise
            stalled = executed & ~trace.reached & jnp.all(held(new_current) == held(current))
            stuck = jnp.where(stalled, true, -1).astype(stuck.dtype)
        carry = (
            new_prev,
            new_current,
            done | holds_goal,
            steps + jnp.where(executed, trace.steps, 0),
            invalid + jnp.where(executed, trace.invalid, 0),
            stuck,
        )
        steps_taken = trace.active & executed
        episode = (trace.tokens, trace.valid, trace.retried & steps_taken, steps_taken)
        subgoals = jnp.where(active, seen, 0), jnp.where(active, true, 0)
        return carry, (view, tokens, subgoals, ok, reached, active, episode, already & active,
                       bad & active)  # fmt: skip

    start_done = held(state)[goal] > 0
    never = jnp.full(state.counts.shape, -1, jnp.int32)  # no stalled subgoal yet
    init = (state if prev_state is None else prev_state, state, start_done, jnp.int32(0),
            jnp.int32(0), never)  # fmt: skip
    (_, final, done, steps, invalid, _), outputs = jax.lax.scan(
        body, init, (jax.random.split(key, budget), proposals[:budget])
    )
    views, tokens, (seen, true), ok, reached, active, episode, already, resampled = outputs
    return ManagerTrace(
        view=views,
        tokens=tokens,
        seen=seen,
        true=true,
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
        already_held=already,
        resampled=resampled,
    )
