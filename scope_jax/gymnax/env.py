"""TextCraft behind the gymnax interface, so that JAX RL libraries (rejax, PureJaxRL,
Stoix) train on it as on any gymnax environment.

It wraps the pure game: `scope_jax.env.core.reset` / `step` do every transition and the
tasks come from `scope_jax.env.tasks`; this module adds only the discrete action set,
the observation vector and the task pool a reset draws from.

Actions are `Discrete(M + G)`:

* `a < M`: craft the recipe of command slot `a` as the command writes it, its inputs in
  the recipe's order and counts. A tag input ("planks") is written as one held member of
  the tag, the way the reference accepts it: a member held in at least the slot's count
  (the most held such member, then the lowest item index), else the most held member (the
  craft then fails for missing items, whichever member is named);
* `M <= a < M + G`: get action `a - M`: `get N x` for the task's j-th gettable item named
  in its commands (first appearance, command slot order), N = how many of x the planner's
  recipe choice needs for one goal from an empty inventory (so that every plan the planner
  finds is this many actions, tested on every goal);
* an empty slot (and any out-of-range index) is `inventory`: a valid action that changes
  nothing. `info["action_mask"]` (and the observation's tail with `mask_in_obs`) is True
  exactly for the actions that would succeed now: filled craft slots whose inputs are
  held, and filled get slots.

Resets draw a task uniformly from `params.pool` (`make_params`: the reference's
`reset(seed=s)` tasks for a range of seeds, or a task file), so a reset is a gather.
`step` is gymnax's (transition, auto-reset on `done`, the same keys and results bit for
bit) but clears the inventory in place instead of building and selecting a whole reset
state and observation every step, and computes the observation and mask once.

Cost (benchmarks/gymnax_throughput.py, CPU): a step with its observation and mask costs
an order of magnitude more than a `core.step` on a structured action. `core.step`
touches only the few inventory entries an action names; the observation writes all
2I + 2M + 2G floats of every env every step, and the mask reads every command slot's
inputs; decoding, the auto-reset and `info` add little beyond computing that observation
and mask (the benchmark's `core_obs` form). A loop that never reads `info["action_mask"]`
does not pay for it (XLA drops the unused computation).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from gymnax.environments import environment, spaces

from scope_jax.env import core
from scope_jax.env.types import Action, ActionKind, Outcome, Task
from scope_jax.gymnax.types import EnvParams, EnvState, ObsLayout, TaskPool
from scope_jax.planning.planner import NODE_BASE, expand, prepare_plan
from scope_jax.world.compiled import MAX_INPUTS, SLOT_EMPTY, SLOT_ITEM, SLOT_TAG, World


def _tag_members(world: World) -> np.ndarray:
    """[T, P] item indices of each tag's members, ascending, -1 padded."""
    item_tag = np.asarray(world.item_tag)
    n_tags = int(item_tag.max()) + 1 if (item_tag >= 0).any() else 1
    rows = [np.flatnonzero(item_tag == t) for t in range(n_tags)]
    out = np.full((n_tags, max(1, max(len(r) for r in rows))), -1, np.int32)
    for t, r in enumerate(rows):
        out[t, : len(r)] = r
    return out


def _mask_tables(world: World, n_tags: int) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Per command id, where the action mask reads each input slot's count and how many it
    needs: ([C + 1, K] int32 positions, [C + 1, K] int32 needs).

    The mask reads every slot's count from one table, [held items (I) | each tag's best
    held member (T) | an entry every need is covered by]: an item input at its item, a tag
    input at I + its tag, an empty input slot at the last entry with need 0. Row C, for an
    empty command slot, needs more than any count. Built once from the world, so that a
    step gathers two rows per command slot instead of looking up the command's recipe and
    then the recipe's kinds, items and counts: those lookups depend on the task alone,
    which changes at every auto-reset, so no loop can hoist them (benchmarks/README.md
    measures the gain)."""
    recipe = np.asarray(world.command_recipe)
    kind = np.asarray(world.recipe_input_kind)[recipe]
    index = np.maximum(np.asarray(world.recipe_input_index)[recipe], 0)
    count = np.asarray(world.recipe_input_count)[recipe]
    covered = world.n_items + n_tags
    where = np.select([kind == SLOT_ITEM, kind == SLOT_TAG],
                      [index, world.n_items + np.minimum(index, n_tags - 1)], covered)  # fmt: skip
    need = np.where(kind == SLOT_EMPTY, 0, count)
    where = np.concatenate([where, np.full((1, where.shape[1]), covered)])
    need = np.concatenate([need, np.full((1, need.shape[1]), np.iinfo(np.int32).max)])
    return jnp.asarray(where, jnp.int32), jnp.asarray(need, jnp.int32)


def filled_slots(task: Task) -> jnp.ndarray:
    """[M] bool: the task's command slots that hold a command (the observation's fill
    mask; the action mask and the token view read only these)."""
    return (jnp.arange(task.commands.shape[-1]) < task.n_commands) & (task.commands >= 0)


def get_slot_bound(world: World) -> int:
    """An upper bound on the gettable items a sampled task's commands name: the goal's
    tree commands' items plus the largest numbers of new ones that `MAX_DISTRACTORS`
    distractors of its pool can add."""
    from scope_jax.world.compiled import MAX_DISTRACTORS

    kind = np.asarray(world.recipe_input_kind)
    index = np.asarray(world.recipe_input_index)
    gettable = np.asarray(world.gettable)
    recipe = np.asarray(world.command_recipe)
    named = [
        {int(x) for x, k in zip(index[r], kind[r], strict=True) if k == SLOT_ITEM and gettable[x]}
        for r in recipe
    ]
    tree, pool = np.asarray(world.goal_tree), np.asarray(world.goal_pool)
    bound = 0
    for g in range(tree.shape[0]):
        base = set().union(*(named[c] for c in np.flatnonzero(tree[g])))
        extra = sorted((len(named[c] - base) for c in np.flatnonzero(pool[g])), reverse=True)
        bound = max(bound, len(base) + sum(extra[:MAX_DISTRACTORS]))
    return bound


def get_table(world: World, task: Task, n_get: int):
    """The task's get actions: ([G] items, [G] counts, number of named gettable items).

    Items: the gettable items the commands name as inputs, in first appearance order.
    Counts: the total the planner's chosen recipes need of the item for one goal from the
    empty inventory (the amount the planner's single `get` of it takes), 1 for an item
    the plan does not use, 0 in empty slots."""
    n_items = world.n_items
    m = task.commands.shape[0]
    valid = (jnp.arange(m) < task.n_commands) & (task.commands >= 0)
    recipe = world.command_recipe[jnp.maximum(task.commands, 0)]
    kind, index = world.recipe_input_kind[recipe], world.recipe_input_index[recipe]
    named = valid[:, None] & (kind == SLOT_ITEM) & world.gettable[jnp.maximum(index, 0)]
    candidate = jnp.where(named, index, -1).reshape(-1)
    position = jnp.arange(candidate.shape[0], dtype=jnp.int32)
    first = jnp.full(n_items + 1, candidate.shape[0], jnp.int32)
    first = first.at[jnp.where(candidate >= 0, candidate, n_items)].min(position)
    keep = (candidate >= 0) & (first[jnp.maximum(candidate, 0)] == position)
    (at,) = jnp.nonzero(keep, size=n_get, fill_value=-1)
    items = jnp.where(at >= 0, candidate[jnp.maximum(at, 0)], -1).astype(jnp.int32)

    plan = prepare_plan(world, task)
    deficit = expand(plan, core.reset(world, task)).deficit
    base = plan.kind == NODE_BASE
    need = (
        jnp.zeros(n_items + 1, jnp.int32)
        .at[jnp.where(base, plan.item, n_items)]
        .add(jnp.where(base, deficit, 0))
    )
    counts = jnp.where(items >= 0, jnp.maximum(need[jnp.maximum(items, 0)], 1), 0)
    return items, counts.astype(jnp.int32), keep.sum().astype(jnp.int32)


class TextCraft(environment.Environment):
    """TextCraft as a gymnax `Environment` (see the module doc for actions and resets,
    `scope_jax.gymnax.types` for the observation layout).

    `mask_in_obs` (static) appends the action mask to the observation, for policies that
    read it there (a masked PPO reads its logits' mask from the observation's tail)."""

    def __init__(self, world: World | None = None, n_get: int | None = None,
                 mask_in_obs: bool = False):  # fmt: skip
        from scope_jax.world.compiled import default_world

        super().__init__()
        self.world = default_world() if world is None else world
        self.n_slots = self.world.max_commands
        self.n_get = get_slot_bound(self.world) if n_get is None else int(n_get)
        self.mask_in_obs = bool(mask_in_obs)
        self.members = jnp.asarray(_tag_members(self.world))
        # Every recipe of the TextCraft data has at most one tag input; `decode` then
        # resolves that one alone (the general path stays for other recipe books).
        tags_per_recipe = (np.asarray(self.world.recipe_input_kind) == SLOT_TAG).sum(axis=1)
        self.one_tag_input = bool(tags_per_recipe.max(initial=0) <= 1)
        self.mask_where, self.mask_need = _mask_tables(self.world, self.members.shape[0])
        self.layout = ObsLayout(self.world.n_items, self.n_slots, self.n_get, self.num_actions,
                                self.mask_in_obs)  # fmt: skip

    # ------------------------------------------------------------------ gymnax API
    @property
    def name(self) -> str:
        return "TextCraft-v0"

    @property
    def num_actions(self) -> int:
        return self.n_slots + self.n_get

    @property
    def default_params(self) -> EnvParams:
        return make_params(self)

    def action_space(self, params: EnvParams | None = None) -> spaces.Discrete:
        return spaces.Discrete(self.num_actions)

    def observation_space(self, params: EnvParams | None = None) -> spaces.Box:
        return spaces.Box(-1.0, float(2**31 - 1), (self.layout.size,), jnp.float32)

    @property
    def world_sizes(self) -> tuple[int, ...]:
        """(items, recipes, commands, command slots, get slots): what params made for this
        env record (`EnvParams.world_sizes`) and every step and reset checks."""
        w = self.world
        return (w.n_items, int(w.recipe_output.shape[0]), int(w.command_recipe.shape[0]),
                self.n_slots, self.n_get)  # fmt: skip

    def check_params(self, params: EnvParams) -> None:
        """Refuse, at trace time, params made for another world or env (`ConfigError`
        naming what differs): their goal, command and item indices would be read as this
        world's, silently."""
        from scope_jax.errors import ConfigError

        pool = params.pool
        width, n_get = pool.task.commands.shape[-1], pool.get_item.shape[-1]
        if params.world_sizes is not None and tuple(params.world_sizes) != self.world_sizes:
            names = ("items", "recipes", "commands", "command slots", "get slots")
            said = ", ".join(f"{n} {a} here, {b} in the params" for n, a, b in
                             zip(names, self.world_sizes, params.world_sizes, strict=True)
                             if a != b)  # fmt: skip
            raise ConfigError(f"params were made for another world or env ({said}); "
                              "make them with make_params(this env)")  # fmt: skip
        if width != self.n_slots or n_get != self.n_get:
            raise ConfigError(f"params' tasks have {width} command slots and {n_get} get "
                              f"slots, this env {self.n_slots} and {self.n_get}; make them "
                              "with make_params(this env)")  # fmt: skip
        if pool.get_item.shape[0] < 1:
            raise ConfigError("params' task pool is empty")

    @functools.partial(jax.jit, static_argnames=("self",))
    def step(self, key, state, action, params=None):
        """gymnax's step (transition, then auto-reset on `done`), with the action mask of
        the state it returns (after an auto-reset: the new episode's) in `info`.

        The same transition, state, observation and key use as gymnax's
        `Environment.step` (tested bit for bit), computed more cheaply: gymnax builds a
        whole reset state and observation every step and selects between them; here the
        reset is applied where it lies (`_reset_where`) and the observation and mask are
        computed once, from the state returned."""
        if params is None:
            params = self.default_params
        self.check_params(params)
        _, key_reset = jax.random.split(key)  # gymnax's split; the transition is deterministic
        stepped, reward, done, info = self._transition(state, action, params)
        state = self._reset_where(key_reset, stepped, done, params)
        obs = jax.lax.stop_gradient(self.get_obs(state))
        return obs, state, reward, done, info | {"action_mask": self.action_mask(state)}

    def _pick_task(self, key, params: EnvParams):
        """The pool entry a reset with `key` draws: (task, get items, get counts)."""
        pool = params.pool
        pick = jax.random.randint(key, (), 0, pool.get_item.shape[0])
        return (jax.tree.map(lambda x: x[pick], pool.task), pool.get_item[pick],
                pool.get_count[pick])  # fmt: skip

    def reset_env(self, key, params: EnvParams):
        self.check_params(params)
        task, get_item, get_count = self._pick_task(key, params)
        state = EnvState(core=core.reset(self.world, task), get_item=get_item,
                         get_count=get_count, time=jnp.int32(0))  # fmt: skip
        return self.get_obs(state), state

    def _reset_where(self, key, state: EnvState, done, params: EnvParams) -> EnvState:
        """`state`, or where `done` the state `reset_env(key)` returns, without building
        that state and its observation: the inventory arrays are cleared where they lie
        (one select over each, which XLA does in place inside `lax.scan`; measured faster
        than scattering zeros into the few entries an episode can touch) and only the
        task's fields are drawn from the pool."""
        task, get_item, get_count = self._pick_task(key, params)
        s = state.core
        pick = lambda new, old: jax.tree.map(lambda a, b: jnp.where(done, a, b), new, old)  # noqa: E731
        new_core = s.replace(
            counts=jnp.where(done, 0, s.counts).astype(s.counts.dtype),
            present=s.present & ~done,
            stamp=jnp.where(done, 0, s.stamp),
            clock=jnp.where(done, 0, s.clock),
            task=pick(task, s.task),
            steps=jnp.where(done, 0, s.steps),
            done=s.done & ~done,
        )
        return EnvState(core=new_core, get_item=pick(get_item, state.get_item),
                        get_count=pick(get_count, state.get_count),
                        time=jnp.where(done, 0, state.time))  # fmt: skip

    def _transition(self, state: EnvState, action, params: EnvParams):
        """One transition without the observation: (state, reward, done, info)."""
        new_core, result = core.step(self.world, state.core, self.decode(state, action))
        crafted = result.outcome == Outcome.CRAFTED
        reward = result.reward + params.craft_bonus * (crafted & ~result.terminated)
        state = state.replace(core=new_core, time=state.time + 1)
        done = result.terminated | (state.time >= params.max_steps_in_episode)
        info = {"outcome": result.outcome, "solved": result.terminated,
                "discount": self.discount(state, params)}  # fmt: skip
        return state, reward, done, info

    def step_env(self, key, state: EnvState, action, params: EnvParams):
        self.check_params(params)
        state, reward, done, info = self._transition(state, action, params)
        return jax.lax.stop_gradient(self.get_obs(state)), state, reward, done, info

    def is_terminal(self, state: EnvState, params: EnvParams):
        return state.core.done | (state.time >= params.max_steps_in_episode)

    def get_obs(self, state: EnvState, params=None, key=None):
        s, task = state.core, state.core.task
        filled = filled_slots(task)
        parts = [
            s.counts,
            jax.nn.one_hot(task.goal, self.world.n_items),
            task.commands,
            filled,
            state.get_item,
            state.get_count,
        ]
        if self.mask_in_obs:
            parts.append(self.action_mask(state))
        return jnp.concatenate([jnp.asarray(p, jnp.float32) for p in parts])

    # ------------------------------------------------------------------ actions
    def decode(self, state: EnvState, action) -> Action:
        """The structured action a discrete action stands for in `state`."""
        world, task = self.world, state.core.task
        a = jnp.asarray(action)
        # Checked at trace time: a float, bool or complex action would be truncated to a
        # slot without a word, and a batch of actions broadcast against one env's task.
        if not jnp.issubdtype(a.dtype, jnp.integer):
            raise TypeError(f"action: expected an integer action index, got dtype {a.dtype}")
        if a.shape != ():
            raise ValueError(f"action: expected one index per env (vmap over envs), got "
                             f"shape {a.shape}")  # fmt: skip
        a = a.astype(jnp.int32)
        is_craft = (a >= 0) & (a < self.n_slots)
        m = jnp.clip(a, 0, self.n_slots - 1)
        j = jnp.clip(a - self.n_slots, 0, self.n_get - 1)
        command = task.commands[m]
        craft_ok = is_craft & (m < task.n_commands) & (command >= 0)
        get_ok = (a >= self.n_slots) & (a < self.num_actions) & (state.get_item[j] >= 0)

        recipe = world.command_recipe[jnp.maximum(command, 0)]
        kind = world.recipe_input_kind[recipe]
        index = world.recipe_input_index[recipe]
        count = world.recipe_input_count[recipe]
        if self.one_tag_input:
            # Resolve the recipe's one tag input alone: the held counts of one tag's
            # members read instead of every input's (decode + core.step 0.41 -> 0.79x
            # core.step's rate at batch 1024, benchmarks/README.md), the same member.
            is_tag = kind == SLOT_TAG
            at = jnp.argmax(is_tag)
            members = self.members[jnp.where(is_tag[at], index[at], 0)]  # [P]
            member = members[jnp.argmax(self._held(state.core, members))]  # [] broadcast
        else:
            members = self.members[jnp.where(kind == SLOT_TAG, index, 0)]  # [K, P]
            pick = jnp.argmax(self._held(state.core, members), axis=1)
            member = jnp.take_along_axis(members, pick[:, None], axis=1)[:, 0]
        inputs = jnp.select([kind == SLOT_ITEM, kind == SLOT_TAG], [index, member], -1)
        n_inputs = jnp.sum(kind != SLOT_EMPTY).astype(jnp.int32)

        kind_out = jnp.select([craft_ok, get_ok], [ActionKind.CRAFT, ActionKind.GET],
                              ActionKind.INVENTORY)  # fmt: skip
        none = jnp.full(MAX_INPUTS, -1, jnp.int32)
        return Action(
            kind=kind_out.astype(jnp.int32),
            item=jnp.select([craft_ok, get_ok], [world.recipe_output[recipe],
                                                 state.get_item[j]], -1).astype(jnp.int32),
            count=jnp.select([craft_ok, get_ok], [world.recipe_output_count[recipe],
                                                  state.get_count[j]], 0).astype(jnp.int32),
            inputs=jnp.where(craft_ok, inputs, none).astype(jnp.int32),
            input_counts=jnp.where(craft_ok, count, 0).astype(jnp.int32),
            n_inputs=jnp.where(craft_ok, n_inputs, 0),
            bad_input=jnp.int32(-1),
        )  # fmt: skip

    def action_mask(self, state: EnvState) -> jnp.ndarray:
        """[K] bool: the actions that succeed from `state` (see the module doc)."""
        s = state.core
        task = s.task
        filled = filled_slots(task)
        # Empty slots read `_mask_tables`' last row, which no count covers.
        row = jnp.where(filled, task.commands, self.mask_where.shape[0] - 1)
        held = jnp.where(s.present, s.counts, -1)
        # A tag slot is satisfiable iff its most held member covers the count.
        tag_best = jnp.where(self.members >= 0, held[jnp.maximum(self.members, 0)], -1).max(1)
        # One gather from [held items | best member per tag | always covered], rather
        # than a gather from each and a select between them, nor a `segment_max` for the
        # tags (the select and the scatter were most of the mask's cost, cfd80ab).
        table = jnp.concatenate([held, tag_best, jnp.array([2**30], held.dtype)])
        craft = jnp.all(table[self.mask_where[row]] >= self.mask_need[row], axis=1)
        return jnp.concatenate([craft, state.get_item >= 0])

    @staticmethod
    def _held(s, items):
        """Counts of `items` (any shape, -1 = none) as the craft check reads them: -1 for
        an item that is not held at all."""
        safe = jnp.maximum(items, 0)
        return jnp.where((items >= 0) & s.present[safe], s.counts[safe], -1)

    # ------------------------------------------------------------------ views
    def token_view(self, state: EnvState, length: int = 64) -> dict:
        """The JAX renderer's tokens of the state, for text policies: `inventory` [length],
        `goal` [length], `commands` [M, length] (empty slots all PAD)."""
        from scope_jax.text import render
        from scope_jax.text.tokenizer import PAD, default_tokenizer

        tables = default_tokenizer().tables
        task = state.core.task
        commands = jax.vmap(lambda c: render.render_command(tables, jnp.maximum(c, 0), length))(
            task.commands
        )
        filled = filled_slots(task)
        return {
            "inventory": render.render_counts(tables, state.core.counts, length),
            "goal": render.render_goal(tables, task.goal, length),
            "commands": jnp.where(filled[:, None], commands, PAD),
        }


def pool_from_tasks(env: TextCraft, tasks: Task) -> TaskPool:
    """A pool of batched `tasks` with their get actions; raises `ConfigError` naming the
    first task whose commands name more gettable items than the env has get slots."""
    from scope_jax.errors import ConfigError

    items, counts, n_named = jax.jit(
        jax.vmap(lambda t: get_table(env.world, t, env.n_get))
    )(tasks)  # fmt: skip
    n_named = np.asarray(n_named)
    if (n_named > env.n_get).any():
        bad = int(np.argmax(n_named > env.n_get))
        raise ConfigError(f"task {bad}: its commands name {int(n_named[bad])} gettable items, "
                          f"more than the env's {env.n_get} get slots")  # fmt: skip
    return TaskPool(task=tasks, get_item=items, get_count=counts)


def reference_tasks(world: World, seeds) -> Task:
    """The tasks the reference's `reset(seed=s)` gives, for each of `seeds`."""
    from scope_jax.env.tasks import goal_index_for_seed, sample_task

    def one(seed):
        return sample_task(jax.random.key(seed), world, goal_index_for_seed(world, seed))

    return jax.jit(jax.vmap(one))(jnp.asarray(seeds, jnp.int32))


def make_params(env: TextCraft, tasks: Task | None = None, n_tasks: int = 4096,
                first_seed: int = 0, max_steps: int = 80,
                craft_bonus: float = 0.0) -> EnvParams:  # fmt: skip
    """Env params whose resets draw from `tasks` (batched `Task`, e.g. a loaded task
    file's `stack`), or by default from the reference's tasks for seeds
    `first_seed .. first_seed + n_tasks - 1` (the goals in turn, `seed % n_goals`: each
    goal as often as any other or once more; distractors drawn as the reference draws
    them)."""
    from scope_jax.errors import ConfigError

    if int(max_steps) < 1:
        raise ConfigError(f"max_steps: an episode needs at least 1 step, got {max_steps}")
    if tasks is None:
        if int(n_tasks) < 1:
            raise ConfigError(f"n_tasks: the pool needs at least 1 task, got {n_tasks}")
        if int(first_seed) < 0:
            raise ConfigError(f"first_seed: seeds are non-negative (as the reference's "
                              f"reset), got {first_seed}")  # fmt: skip
        tasks = reference_tasks(env.world, np.arange(first_seed, first_seed + n_tasks))
    elif tasks.goal.shape[0] < 1:
        raise ConfigError("tasks: the pool needs at least 1 task, got none")
    return EnvParams(pool=pool_from_tasks(env, tasks), max_steps_in_episode=int(max_steps),
                     craft_bonus=float(craft_bonus), world_sizes=env.world_sizes)  # fmt: skip
