"""The functional env: jit / vmap / scan, strict commands, tasks and task files."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from scope_jax.env import core, tasks
from scope_jax.env.types import Action, ActionKind, Outcome
from scope_jax.errors import ConfigError
from scope_jax.reference import reference_env


def _item(book, name):
    return book.items.index("minecraft:" + name.replace(" ", "_"))


def test_step_jits_vmaps_and_scans(book, world):
    logs, planks = _item(book, "oak logs"), _item(book, "oak planks")
    get = Action.make(ActionKind.GET, logs, 2)
    craft = Action.make(ActionKind.CRAFT, planks, 4, [logs], [1])
    actions = jax.tree.map(lambda *x: jnp.stack(x), get, craft, craft, craft)
    task = tasks.sample_task(jax.random.key(0), world, 0)

    def episode(task):
        state = core.reset(world, task)
        return jax.lax.scan(lambda s, a: core.step(world, s, a), state, actions)

    states, results = jax.jit(jax.vmap(episode))(jax.tree.map(lambda x: jnp.stack([x, x, x]), task))
    assert np.asarray(results.outcome)[0].tolist() == [
        Outcome.GOT,
        Outcome.CRAFTED,
        Outcome.CRAFTED,
        Outcome.MISSING_ITEMS,
    ]
    assert int(states.counts[1, planks]) == 8 and not bool(states.present[1, logs])
    assert int(states.steps[2]) == 4


def test_strict_commands_needs_the_recipe_in_the_task(book, world):
    logs, planks = _item(book, "oak logs"), _item(book, "oak planks")
    commands = ["craft 4 stick using 2 planks"]  # no planks recipe in the task
    task = tasks.make_task(book, world, "stick", commands)
    state = core.reset(world, task)
    state, _ = core.step(world, state, Action.make(ActionKind.GET, logs, 1))
    craft = Action.make(ActionKind.CRAFT, planks, 4, [logs], [1])
    _, loose = core.step(world, state, craft)
    _, strict = core.step(world, state, craft, strict_commands=True)
    assert int(loose.outcome) == Outcome.CRAFTED
    assert int(strict.outcome) == Outcome.NOT_IN_TASK and not bool(strict.valid)


def test_sampled_tasks_hold_tree_plus_at_most_ten_pool_distractors(book, world):
    sample = jax.jit(jax.vmap(lambda k, g: tasks.sample_task(k, world, g)))
    keys = jax.random.split(jax.random.key(3), world.n_goals)
    batch = sample(keys, jnp.arange(world.n_goals))
    tree, pool = np.asarray(world.goal_tree), np.asarray(world.goal_pool)
    for g in range(world.n_goals):
        n = int(batch.n_commands[g])
        ids = np.asarray(batch.commands[g])
        assert (ids[n:] == -1).all() and len(set(ids[:n])) == n
        chosen = np.zeros(world.n_commands, bool)
        chosen[ids[:n]] = True
        assert (chosen & tree[g]).sum() == tree[g].sum()
        extra = chosen & ~tree[g]
        assert (extra <= pool[g]).all()
        assert extra.sum() == min(10, pool[g].sum())
    again = sample(keys, jnp.arange(world.n_goals))
    assert (np.asarray(again.commands) == np.asarray(batch.commands)).all()


@pytest.mark.parametrize("seed", [0, 1, 57, 396, 500])
def test_seeded_reset_matches_reference_goal_and_command_tree(seed, book):
    """The goal of a seed is the reference's; the commands are the goal's tree plus
    min(10, pool) distractors from its pool on both sides, not the same distractors: ours
    are drawn from the seed's PRNG key, the reference's by `random.sample` of a set, which
    differs with PYTHONHASHSEED (a deliberate deviation; explicit task files give both
    sides the same commands, test_textenv_differential.py)."""
    from scope_jax.text.textenv import TextCraftEnv

    env = TextCraftEnv()
    obs, info = env.reset(seed=seed)
    ref = reference_env()
    ref_obs, _ = ref.reset(seed=seed)
    assert env.goal == ref.goal
    ours = set(info["commands"])
    theirs = set(ref_obs.split("\n\n")[0].split("\n")[1:])
    tree = {book.recipes[k].command for k in book.tree_recipes(ref.goal)}
    pool = {book.recipes[k].command for k in book.distractor_pool(ref.goal)}
    assert tree <= theirs and tree <= ours
    assert ours - tree <= pool and theirs - tree <= pool
    assert len(ours - tree) == min(10, len(pool))
    assert obs.endswith(ref_obs.split("\n\n")[1])


def test_adapt_file_loads_every_game(book, world, adapt_path):
    loaded = tasks.load_task_file(adapt_path, book)
    assert loaded.errors == [] and len(loaded.records) == 200
    batch = loaded.stack(book, world)
    assert batch.commands.shape == (200, world.max_commands)
    assert int(batch.n_commands.max()) <= world.max_commands


def test_task_file_errors_name_line_and_item_and_keep_good_lines(book):
    lines = [
        '{"goal": "stick", "commands": ["craft 4 stick using 2 planks"]}',
        "not json",
        '{"goal": "unobtainium", "commands": []}',
        '{"goal": "stick", "commands": ["craft 9 stick using 1 dirt"]}',
        '{"commands": []}',
        '["a list"]',
        '{"goal": "stick", "commands": "craft 4 stick using 2 planks"}',
        "",
        '{"goal": "oak planks", "commands": ["craft 4 oak planks using 1 oak logs"], "id": 7}',
    ]
    loaded = tasks.parse_task_lines(lines, book, "games.jsonl")
    assert [r.line for r in loaded.records] == [1, 9]
    assert loaded.records[1].meta == {"id": 7}
    text = "\n".join(loaded.errors)
    assert "games.jsonl:2: not JSON" in text
    assert "games.jsonl:3: unknown goal 'unobtainium'" in text
    assert "games.jsonl:4: unknown command 'craft 9 stick using 1 dirt'" in text
    assert "games.jsonl:5: missing or non-string field 'goal'" in text
    assert "games.jsonl:6: expected a JSON object" in text
    assert "games.jsonl:7: field 'commands' must be a list of strings" in text


def test_task_file_with_too_many_commands_or_not_utf8(book, world, tmp_path):
    from scope_jax.errors import ConfigError

    command = "craft 4 stick using 2 planks"
    wide = json.dumps({"goal": "stick", "commands": [command] * (world.max_commands + 1)})
    good = json.dumps({"goal": "stick", "commands": [command]})
    loaded = tasks.parse_task_lines([wide, good], book, "games.jsonl", world.max_commands)
    assert [r.line for r in loaded.records] == [2]
    assert loaded.errors == [f"games.jsonl:1: {world.max_commands + 1} commands, more than "
                             f"the task width {world.max_commands}"]  # fmt: skip
    assert len(loaded.stack(book, world).goal) == 1
    with pytest.raises(ConfigError, match="exceed the task width"):
        tasks.make_task(book, world, "stick", [command] * (world.max_commands + 1))
    binary = tmp_path / "games.jsonl"
    binary.write_bytes(b'{"goal": "stick"}\n\xff\xfe\n')
    with pytest.raises(ConfigError, match="games.jsonl: not UTF-8 text"):
        tasks.load_task_file(str(binary), book)


def test_make_task_names_every_unknown(book, world):
    with pytest.raises(tasks.UnknownTaskItem, match="unknown goal 'nope'.*unknown command 'x'"):
        tasks.make_task(book, world, "nope", ["x"])


def test_text_env_reset_rejects_bad_options_clearly():
    from scope_jax.text.textenv import TextCraftEnv

    env = TextCraftEnv()
    with pytest.raises(ValueError, match="needs 'goal'"):
        env.reset(options={"goal": "stick"})
    with pytest.raises(tasks.UnknownTaskItem, match="unknown command 'craft 1 moon'"):
        env.reset(options={"goal": "stick", "commands": ["craft 1 moon"]})
    with pytest.raises(ConfigError, match=r"commands\[1\] is 5, not a command string"):
        env.reset(options={"goal": "stick", "commands": ["craft 4 stick using 2 planks", 5]})
    with pytest.raises(ConfigError, match="unknown key\\(s\\) 'gaol'; known: 'goal'"):
        env.reset(options={"gaol": "stick", "commands": []})
    with pytest.raises(RuntimeError, match="reset"):
        TextCraftEnv().step("inventory")
    env.reset(seed=3)
    assert env.step(None)[0].startswith("Could not execute None")
