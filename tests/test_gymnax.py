"""The gymnax view of TextCraft: the same game as `core.step`, every planner plan
expressible in its discrete actions, auto-reset, spaces, the action mask, no retrace."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from scope_jax.env import core
from scope_jax.env.types import ActionKind, Outcome
from scope_jax.gymnax import TextCraft, make, make_params
from scope_jax.planning.planner import action_to_text, plan_action, prepare_plan
from scope_jax.world.compiled import SLOT_TAG, default_book

STEPS = 32  # the planner solves every goal in at most 27 steps


@pytest.fixture(scope="module")
def env_all():
    """The env, and params over the reference's tasks for seeds 0..396 (every goal once)."""
    env = TextCraft()
    return env, make_params(env, n_tasks=env.world.n_goals)


def _task_state(env, params, i):
    pool = params.pool
    task = jax.tree.map(lambda x: x[i], pool.task)
    from scope_jax.gymnax.types import EnvState

    return EnvState(core=core.reset(env.world, task), get_item=pool.get_item[i],
                    get_count=pool.get_count[i], time=jnp.int32(0))  # fmt: skip


def _same(a, b):
    pairs = zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    return jnp.all(jnp.stack([jnp.all(x == y) for x, y in pairs]))


@pytest.fixture(scope="module")
def planner_streams(env_all):
    """For every goal: the planner's rollout, each action matched to the discrete action
    that should stand for it (the craft's command slot, the get's item slot), checked to
    decode to exactly the planner's action, and stepped both ways."""
    env, params = env_all
    world = env.world

    def episode(i):
        start = _task_state(env, params, i)
        plan = prepare_plan(world, start.core.task)

        def body(carry, _):
            gym, ref = carry
            wanted = plan_action(world, plan, ref)
            ref_next, result = core.step(world, ref, wanted)
            command = world.recipe_command[jnp.maximum(result.recipe, 0)]
            slot = jnp.argmax(gym.core.task.commands == command)
            get = env.n_slots + jnp.argmax(gym.get_item == wanted.item)
            index = jnp.where(wanted.kind == ActionKind.CRAFT, slot, get)
            found = _same(env.decode(gym, index), wanted)
            active = ~ref.done
            _, gym_next, reward, _, _ = env.step_env(jax.random.key(0), gym, index, params)
            same = _same(gym_next.core, ref_next) & (reward == result.reward)

            def keep(new, old):
                return jax.tree.map(lambda a, b: jnp.where(active, a, b), new, old)

            return (keep(gym_next, gym), keep(ref_next, ref)), (active, found, same, index)

        (gym, ref), out = jax.lax.scan(body, (start, start.core), None, length=STEPS)
        return ref.done, out

    solved, (active, found, same, index) = jax.jit(jax.vmap(episode))(jnp.arange(env.world.n_goals))
    return tuple(np.asarray(x) for x in (solved, active, found, same, index))


def test_every_planner_plan_is_expressible_on_every_goal(planner_streams):
    solved, active, found, same, _ = planner_streams
    assert solved.all(), np.flatnonzero(~solved)
    missing = active & ~found
    assert not missing.any(), f"goals whose planner action has no discrete action: " \
                              f"{sorted(set(np.nonzero(missing)[0].tolist()))}"  # fmt: skip


def test_planner_stream_transitions_equal_core_step(planner_streams):
    _, active, _, same, _ = planner_streams
    assert (same | ~active).all()


def test_random_streams_equal_core_step_and_mask_says_success(env_all):
    """Random actions through gymnax's `step` (with auto-reset): each transition is
    `core.step` of the decoded action, a reset follows `done`, and the mask held before
    the step says exactly whether the step succeeded (got or crafted)."""
    env, params = env_all
    world = env.world

    def body(carry, key):
        state, mask = carry
        k_act, k_step = jax.random.split(key)
        action = jax.random.randint(k_act, (), 0, env.num_actions)
        ref, result = core.step(world, state.core, env.decode(state, action))
        obs, new, reward, done, info = env.step(k_step, state, action, params)
        stepped = state.replace(core=ref, time=state.time + 1)
        _, reset_state = env.reset_env(jax.random.split(k_step)[1], params)
        expected = jax.tree.map(lambda r, s: jnp.where(done, r, s), reset_state, stepped)
        ok = _same(new, expected) & (reward == result.reward) & (info["outcome"] == result.outcome)
        succeeded = (result.outcome == Outcome.GOT) | (result.outcome == Outcome.CRAFTED)
        mask_ok = mask[action] == succeeded
        obs_ok = jnp.all(obs == env.get_obs(new))
        return (new, info["action_mask"]), (ok, mask_ok, obs_ok, done, result.outcome)

    def run(key):
        k0, k1 = jax.random.split(key)
        _, state = env.reset(k0, params)
        _, out = jax.lax.scan(body, (state, env.action_mask(state)), jax.random.split(k1, 120))
        return out

    ok, mask_ok, obs_ok, done, outcome = (
        np.asarray(x) for x in jax.jit(jax.vmap(run))(jax.random.split(jax.random.key(1), 64))
    )  # fmt: skip
    assert ok.all() and obs_ok.all()
    assert mask_ok.all()
    assert done.any()  # time limits at least: resets were exercised
    assert (outcome == Outcome.CRAFTED).any() and (outcome == Outcome.MISSING_ITEMS).any()


def test_one_tag_decode_equals_the_general_decode(env_all):
    """`decode` resolves a recipe's one tag input alone (every recipe of the data has at
    most one): along random streams it gives exactly the action the general path (every
    input's tag members read) gives, and the streams hold crafts whose tag input is
    resolved to a held member, so the pick itself is compared."""
    import copy

    env, params = env_all
    assert env.one_tag_input
    general = copy.copy(env)
    general.one_tag_input = False
    world = env.world

    def body(state, key):
        k_act, k_step = jax.random.split(key)
        action = jax.random.randint(k_act, (), 0, env.num_actions)
        fast, slow = env.decode(state, action), general.decode(state, action)
        command = state.core.task.commands[jnp.clip(action, 0, env.n_slots - 1)]
        kind = world.recipe_input_kind[world.command_recipe[jnp.maximum(command, 0)]]
        held = state.core.present[jnp.maximum(fast.inputs, 0)] & (fast.inputs >= 0)
        resolved = (fast.kind == ActionKind.CRAFT) & jnp.any((kind == SLOT_TAG) & held)
        new = env.step(k_step, state, action, params)[1]
        return new, (_same(fast, slow), resolved)

    def run(key):
        k0, k1 = jax.random.split(key)
        _, state = env.reset(k0, params)
        return jax.lax.scan(body, state, jax.random.split(k1, 120))[1]

    same, resolved = (np.asarray(x) for x in jax.jit(jax.vmap(run))(
        jax.random.split(jax.random.key(2), 64)))  # fmt: skip
    assert same.all()
    assert resolved.sum() > 10


def test_step_equals_gymnax_base_step_bit_for_bit(env_all):
    """`TextCraft.step` (reset in place, observation once) returns exactly what gymnax's
    own `Environment.step` (a whole reset built and selected every step) returns, on
    random streams long enough for many auto-resets with non-empty inventories, the
    planner's actions mixed in so that goals are crafted and episodes end early too."""
    _, params = env_all
    params = params.replace(max_steps_in_episode=24)
    # The mask in the observation: the plain observation is its head, and the mask is
    # then computed in the step as well as read from `info`.
    _check_step_equals_base_step(TextCraft(mask_in_obs=True), params)


def _check_step_equals_base_step(env, params):
    from gymnax.environments import environment

    def body(carry, key):
        state, base_state = carry
        k_act, k_step, k_coin = jax.random.split(key, 3)
        plan = prepare_plan(env.world, state.core.task)
        wanted = plan_action(env.world, plan, state.core)
        slot = jnp.argmax(
            state.core.task.commands
            == env.world.recipe_command[
                jnp.maximum(env.world.output_recipes[jnp.maximum(wanted.item, 0), 0], 0)
            ]
        )
        planned = jnp.where(
            wanted.kind == ActionKind.CRAFT,
            slot,
            env.n_slots + jnp.argmax(state.get_item == wanted.item),
        )
        action = jnp.where(
            jax.random.bernoulli(k_coin, 0.5),
            planned,
            jax.random.randint(k_act, (), 0, env.num_actions),
        )
        mine = env.step(k_step, state, action, params)
        theirs = environment.Environment.step(env, k_step, base_state, action, params)
        same = _same(mine[:4], theirs[:4]) & _same({k: mine[4][k] for k in theirs[4]}, theirs[4])
        return (mine[1], theirs[1]), (same, mine[3], mine[4]["solved"])

    def run(key):
        k0, k1 = jax.random.split(key)
        _, state = env.reset(k0, params)
        return jax.lax.scan(body, (state, state), jax.random.split(k1, 100))[1]

    same, done, solved = (
        np.asarray(x) for x in jax.jit(jax.vmap(run))(jax.random.split(jax.random.key(7), 32))
    )
    assert same.all(), np.argwhere(~same)[:5]
    assert done.sum() > 32 and solved.any()  # resets by the time limit and by crafting


def test_planner_episode_replayed_as_text_has_the_same_outcome(env_all, planner_streams):
    """The discrete actions of planner episodes, written out as action strings, played
    through `TextCraftEnv`: same rewards, the goal crafted at the same step, same
    final inventory."""
    from scope_jax import TextCraftEnv
    from scope_jax.env.tasks import task_commands, task_goal_name

    env, params = env_all
    book = default_book()
    _, active, _, _, index = planner_streams
    text_env = TextCraftEnv()
    step = jax.jit(lambda s, a: env.step_env(jax.random.key(0), s, a, params))
    for i in (0, 150, 396):  # a shallow, a middle and a deep goal
        state = _task_state(env, params, i)
        task = state.core.task
        text_env.reset(options={"goal": task_goal_name(book, task),
                                "commands": task_commands(book, task)})  # fmt: skip
        for t in np.flatnonzero(active[i]):
            text = action_to_text(book, env.decode(state, int(index[i, t])))
            _, reward, terminated, _, _ = text_env.step(text)
            _, state, gym_reward, _, info = step(state, int(index[i, t]))
            assert reward == float(gym_reward) and terminated == bool(info["solved"]), (i, t)
        assert terminated
        counts = np.zeros(env.world.n_items, np.int64)
        for item, amount in text_env.inventory.items():
            counts[book.items.index(item)] = amount
        assert (counts == np.asarray(state.core.counts)).all()


def test_spaces_sample_valid_shapes(env_all):
    env, params = env_all
    keys = jax.random.split(jax.random.key(2), 32)
    actions = jax.vmap(env.action_space(params).sample)(keys)
    assert actions.shape == (32,) and (actions >= 0).all() and (actions < env.num_actions).all()
    obs, _ = jax.vmap(env.reset, in_axes=(0, None))(keys, params)
    space = env.observation_space(params)
    assert obs.shape == (32, *space.shape) and space.sample(keys[0]).shape == space.shape
    assert bool(jax.vmap(space.contains)(obs).all())


def test_observation_fields_follow_the_layout(env_all):
    env, params = env_all
    obs, state = env.reset(jax.random.key(3), params)
    f = {name: np.asarray(obs[s]) for name, s in env.layout.slices().items()}
    task = state.core.task
    assert f["goal"].argmax() == int(task.goal) and f["goal"].sum() == 1
    assert (f["commands"] == np.asarray(task.commands)).all()
    assert f["filled"].sum() == int(task.n_commands)
    assert (f["get_item"] == np.asarray(state.get_item)).all() and not f["counts"].any()
    masked = TextCraft(mask_in_obs=True)
    obs_m, state_m = masked.reset(jax.random.key(3), params)
    tail = np.asarray(obs_m[masked.layout.slices()["mask"]])
    assert (tail == np.asarray(masked.action_mask(state_m))).all()


def test_no_retrace_under_jit(env_all):
    env, params = env_all
    traces = {"step": 0}

    def step(key, state, action):
        traces["step"] += 1
        return env.step(key, state, action, params)

    jitted = jax.jit(step)
    _, state = env.reset(jax.random.key(4), params)
    for a in range(5):
        _, state, _, _, _ = jitted(jax.random.key(a), state, jnp.int32(a))
    assert traces["step"] == 1


def test_params_of_another_world_or_env_and_bad_actions_are_refused_by_name(env_all, tmp_path):
    """Params carry the sizes of the world and env they were made for; a step or reset with
    another's is refused at trace time (an env over a 3-recipe world read the default
    params' goal 363 as an item of its own 50, silently). Actions must be one integer
    index: a float was truncated to a slot, a batch broadcast against one task."""
    import shutil

    from scope_jax.errors import ConfigError
    from scope_jax.world.compiled import compile_world
    from scope_jax.world.recipes import RecipeBook, default_recipe_dir

    env, params = env_all
    key = jax.random.key(0)
    _, state = env.reset(key, params)
    folder = tmp_path / "recipes"
    folder.mkdir()
    for name in ("stick.json", "oak_planks.json", "crafting_table.json"):
        shutil.copy(f"{default_recipe_dir()}/{name}", folder / name)
    small = TextCraft(world=compile_world(RecipeBook(str(folder))))
    small_params = make_params(small, n_tasks=4)
    assert small.world_sizes != env.world_sizes
    with pytest.raises(ConfigError, match="another world or env .*items"):
        small.reset(key, params)
    with pytest.raises(ConfigError, match="another world or env"):
        env.step(key, state, 0, small_params)
    other_env = TextCraft(n_get=env.n_get + 1)
    with pytest.raises(ConfigError, match="get slots"):
        env.reset(key, make_params(other_env, n_tasks=4))
    # Hand-built params (no recorded sizes) are still checked by their shapes.
    with pytest.raises(ConfigError, match="command slots"):
        small.reset(key, params.replace(world_sizes=None))
    for bad, error, words in ((1.7, TypeError, "integer action index, got dtype float"),
                              (True, TypeError, "got dtype bool"),
                              (jnp.array([1, 2]), ValueError, "one index per env")):  # fmt: skip
        with pytest.raises(error, match=words):
            env.step(key, state, bad, params)
    for kwargs, words in (({"n_tasks": 0}, "n_tasks"), ({"first_seed": -5}, "first_seed"),
                          ({"max_steps": 0}, "max_steps")):  # fmt: skip
        with pytest.raises(ConfigError, match=words):
            make_params(env, **kwargs)
    # The right params and an integer action still step.
    _, _, _, done, _ = env.step(key, state, jnp.int32(0), params)
    assert done.shape == ()


def test_make_names_the_bad_id():
    from scope_jax.errors import ConfigError

    with pytest.raises(ConfigError, match="TextCraft-v9"):
        make("TextCraft-v9")


def test_token_view_renders_the_goal(env_all):
    from scope_jax.text import render
    from scope_jax.text.tokenizer import default_tokenizer

    env, params = env_all
    _, state = env.reset(jax.random.key(5), params)
    view = env.token_view(state, 32)
    expected = render.render_goal(default_tokenizer().tables, state.core.task.goal, 32)
    assert (np.asarray(view["goal"]) == np.asarray(expected)).all()
    assert view["commands"].shape == (env.n_slots, 32) and not np.asarray(view["inventory"]).any()


def test_throughput_benchmark_runs_and_reports_the_ratio(tmp_path, capsys, env_all):
    import json
    import os
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    sys.path.insert(0, root)
    try:
        from benchmarks import gymnax_throughput
    finally:
        sys.path.remove(root)
    with pytest.raises(SystemExit):
        gymnax_throughput.parse_args(["--steps", "0"])
    assert "--steps" in capsys.readouterr().err
    out = tmp_path / "g.json"
    gymnax_throughput.main(["--batch-sizes", "4", "--steps", "3", "--repeats", "1",
                            "--min-time", "0", "--tasks", "16", "--output", str(out)])  # fmt: skip
    row = json.loads(out.read_text())["forms"]["4"]
    forms = ("core", "decode_core", "core_obs", "core_obs_hoisted", "gymnax", "gymnax_no_mask",
             "gymnax_lookup_mask", "gymnax_base")  # fmt: skip
    for form in forms:
        assert row[form]["steps_per_s"] == pytest.approx(3 * 4 / row[form]["best_s"])
    for form in forms[2:]:
        assert row[f"ratio_{form}_to_core"] == pytest.approx(
            row[form]["steps_per_s"] / row["core"]["steps_per_s"]
        )
    assert row["ratio_gymnax_to_core_obs"] == pytest.approx(
        row["gymnax"]["steps_per_s"] / row["core_obs"]["steps_per_s"]
    )
    # The benchmark's earlier mask, its comparator, is the env's mask along random streams.
    env, params = env_all

    def body(state, key):
        k_act, k_step = jax.random.split(key)
        action = jax.random.randint(k_act, (), 0, env.num_actions)
        _, state, _, _, info = env.step(k_step, state, action, params)
        return state, jnp.all(gymnax_throughput.lookup_mask(env, state) == info["action_mask"])

    def run(key):
        _, state = env.reset(key, params)
        return jax.lax.scan(body, state, jax.random.split(key, 100))[1]

    assert np.asarray(jax.jit(jax.vmap(run))(jax.random.split(jax.random.key(2), 32))).all()


def test_make_gives_a_steppable_env_on_the_reference_tasks():
    """`make("TextCraft-v0")` with a small pool: the env and params reset and step, the
    pool is the reference's tasks for the seeds asked, and the keyword arguments reach
    the env (`mask_in_obs`) and the params (`max_steps`)."""
    from scope_jax.reference import reference_env

    env, params = make("TextCraft-v0", n_tasks=3, first_seed=5, max_steps=7, mask_in_obs=True)
    assert env.mask_in_obs and params.max_steps_in_episode == 7
    # The goals are the reference package's own for seeds 5, 6 and 7.
    ref, book = reference_env(), default_book()
    for k, seed in enumerate(range(5, 8)):
        ref.reset(seed=seed)
        assert book.items[int(params.pool.task.goal[k])] == ref.goal, seed
    obs, state = env.reset(jax.random.key(0), params)
    assert obs.shape == env.observation_space(params).shape
    obs, state, reward, done, info = env.step(jax.random.key(1), state, 0, params)
    assert obs.shape == (env.layout.size,) and info["action_mask"].shape == (env.num_actions,)
    assert int(state.time) == 1 and not bool(done)


def _readme_rejax_example() -> str:
    """The README's "Use it with your RL library" code block, as a user copies it."""
    import os
    import re

    readme = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                          "README.md")  # fmt: skip
    with open(readme) as fp:
        text = fp.read()
    section = text.split("## Use it with your RL library", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_readme_trains_rejax_ppo_on_the_env_with_no_adapter(capsys):
    """The README's rejax example, run as written but for a smaller budget: PPO.create on
    `make("TextCraft-v0")` and three seeds vmapped in one jitted program, no glue code.
    Skipped where rejax (`pip install -e '.[rl]'`) is not installed."""
    pytest.importorskip("rejax")
    code = _readme_rejax_example()
    budget = "settings = dict(total_timesteps=262_144, num_envs=64, num_steps=64, eval_freq=65_536)"
    assert budget in code and "PPO.create(env=env, env_params=params" in code
    code = code.replace(budget, "settings = dict(total_timesteps=1024, num_envs=8, "
                                "num_steps=16, eval_freq=512)")  # fmt: skip
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    returns = np.asarray(scope["returns"])
    assert returns.shape[0] == 3 and returns.ndim == 3  # seeds, evaluations, episodes
    assert ((returns >= 0) & (returns <= 1)).all()  # a game's return is its success
    printed = capsys.readouterr().out.strip().splitlines()
    assert len(printed) >= 3  # one row of mean returns per seed
