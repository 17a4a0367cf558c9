"""Suboptimal demonstrations: every kept trajectory replays in the true env to its goal
with the recorded validities, the injected share is the configured rate, and a chunk is
a pure function of its key (not of the lane schedule)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from scope_jax.data.demos import (
    DemoConfig,
    Demos,
    demo_stats,
    make_generate,
    plans_depend_on_goal_only,
    replay,
    split_by_task,
    task_instance_ids,
)
from scope_jax.env.tasks import sample_task
from scope_jax.env.types import ActionKind
from scope_jax.planning.planner import prepare_plan

N = 4096  # ~31K steps: the injected share's standard error is ~0.17 points
CONFIG = DemoConfig(n_trajectories=N, lanes=512)


@pytest.fixture(scope="module")
def generate(world):
    return jax.jit(make_generate(CONFIG, world))


@pytest.fixture(scope="module")
def demos(generate):
    return jax.device_get(generate(jax.random.key(11)))


def test_every_trajectory_replays_to_its_goal(world, demos):
    assert np.asarray(demos.success).all()  # nothing hit the cap at this size

    @jax.jit
    def run(tasks, actions):
        states, results = jax.vmap(lambda t, a: replay(world, t, a))(tasks, actions)
        return states.counts[:, 0].any(), states.steps[:, 3], results  # keep the output small

    first_nonempty, steps_3, results = jax.device_get(run(demos.tasks(world), demos.actions()))
    mask = np.asarray(demos.step_mask())
    np.testing.assert_array_equal(np.asarray(results.valid)[mask], demos.valid[mask])
    np.testing.assert_array_equal(np.asarray(results.outcome)[mask], demos.outcome[mask])
    last = demos.length.astype(int) - 1
    rows = np.arange(demos.n)
    assert np.asarray(results.terminated)[rows, last].all()
    assert (np.asarray(results.terminated) & mask).sum() == demos.n  # only the last step
    # The state before step 0 is empty and steps count up.
    assert not first_nonempty
    np.testing.assert_array_equal(steps_3, 3)
    # Padding is zero beyond the length.
    assert not demos.injected[~mask].any() and not demos.kind[~mask].any()


def test_injected_share_and_kinds(demos):
    stats = demo_stats(demos)
    assert abs(stats["injected_share"] - CONFIG.inject_rate) <= 0.01, stats
    mask = np.asarray(demos.step_mask())
    injected = demos.injected & mask
    # Random actions are gets (counts 1..4) and commands (recorded with their id).
    gets = injected & (demos.kind == ActionKind.GET)
    crafts = injected & (demos.kind == ActionKind.CRAFT)
    assert (gets | crafts)[injected].all()
    assert abs(gets.sum() / injected.sum() - CONFIG.get_share) < 0.05
    assert set(np.unique(demos.count[gets]).tolist()) == {1, 2, 3, 4}
    assert (demos.command[crafts] >= 0).all() and (demos.command[mask & ~crafts] == -1).all()
    # The planner's own actions are always valid; random ones are often not.
    assert demos.valid[mask & ~demos.injected].all()
    assert not demos.valid[injected].all()


def test_injected_commands_are_written_as_the_command(book, demos):
    """A random command is executed exactly as written: a tag input is stored as -1."""
    mask = np.asarray(demos.step_mask()) & demos.injected & (demos.kind == ActionKind.CRAFT)
    seen_tag = False
    for s, t in zip(*np.nonzero(mask), strict=True):
        command = book.commands[demos.command[s, t]]
        assert command.startswith(f"craft {demos.count[s, t]} ")
        n = int(demos.n_inputs[s, t])
        parts = command.split(" using ")[1].split(", ")
        assert len(parts) == n
        for j, part in enumerate(parts):
            count, name = part.split(" ", 1)
            assert int(demos.input_counts[s, t, j]) == int(count)
            written = int(demos.inputs[s, t, j])
            item = book.item_for_name(name)
            if book.is_tag(item):
                seen_tag = True
                assert written == len(book.items) + book.tags.index(item)
            else:
                assert book.items[written] == item
    assert seen_tag


def test_goals_and_tasks_are_drawn_by_sample_task(world, demos):
    goals = np.asarray(demos.goal_index)
    assert len(np.unique(goals)) > 350  # 4096 uniform draws over 397 goals
    tasks = demos.tasks(world)
    assert (np.asarray(tasks.goal) == np.asarray(world.goals)[goals]).all()
    tree = np.asarray(world.goal_tree)[goals]
    held = np.zeros_like(tree)
    rows = np.repeat(np.arange(demos.n), demos.commands.shape[1])
    cmds = demos.commands.reshape(-1).astype(int)
    held[rows[cmds >= 0], cmds[cmds >= 0]] = True
    assert (held >= tree).all()  # every tree command is in the task


def test_deterministic_and_independent_of_the_lane_schedule(world, generate, demos):
    again = jax.device_get(generate(jax.random.key(11)))
    for a, b in zip(jax.tree.leaves(demos), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(a, b)
    other = jax.device_get(generate(jax.random.key(12)))
    assert not np.array_equal(other.goal_index, demos.goal_index)
    # A smaller chunk, other lanes and capacities: the same first trajectories.
    small = DemoConfig(n_trajectories=300, lanes=37, capacities=(48,))
    head = jax.device_get(jax.jit(make_generate(small, world))(jax.random.key(11)))
    for a, b in zip(jax.tree.leaves(head), jax.tree.leaves(demos), strict=True):
        np.testing.assert_array_equal(a, b[:300])


def test_plans_prepared_per_goal_match_the_sampled_task(world):
    """The generator prepares plans once per goal; that is exact for sampled tasks."""
    assert plans_depend_on_goal_only(world)
    goals = jnp.arange(0, world.n_goals, 7)

    @jax.jit
    def both(key):
        tree_only = jax.vmap(lambda g: sample_task(key, world, g, n_distractors=0))(goals)
        sampled = jax.vmap(lambda g: sample_task(jax.random.fold_in(key, g), world, g))(goals)
        prep = jax.vmap(lambda t: prepare_plan(world, t))
        return prep(tree_only), prep(sampled)

    a, b = both(jax.random.key(5))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)


def test_split_by_task_instance(demos):
    # Instances of 1 to 4 trajectories: copy the tasks in blocks to make shared instances.
    copies = np.arange(demos.n) % 4 + 1
    base = np.repeat(np.arange(demos.n), copies)[: demos.n]
    shared = jax.tree.map(lambda x: np.asarray(x)[base], demos)
    ids = task_instance_ids(shared)
    n_instances = int(ids.max()) + 1
    assert 10 < n_instances < shared.n  # the hand-made case has copies to split
    split = split_by_task(shared, jax.random.key(0), n_valid=7, n_test=5)
    parts = [split["train"], split["valid"], split["test"], split["dropped"]]
    # Every trajectory in exactly one part; held-out splits of distinct instances.
    assert sorted(np.concatenate(parts).tolist()) == list(range(shared.n))
    assert len(split["test"]) == len(set(ids[split["test"]].tolist())) == 5
    assert len(split["valid"]) == len(set(ids[split["valid"]].tolist())) == 7
    groups = [set(ids[p].tolist()) for p in parts[:3]]
    assert not (groups[0] & groups[1] or groups[0] & groups[2] or groups[1] & groups[2])
    # The dropped ones are exactly the other copies of the held-out instances, and each
    # held-out trajectory is its instance's first.
    held = groups[1] | groups[2]
    assert sorted(split["dropped"].tolist()) == sorted(
        i for i in range(shared.n) if ids[i] in held and i not in set(parts[1]) | set(parts[2])
    )
    for i in np.concatenate([split["valid"], split["test"]]):
        assert i == np.flatnonzero(ids == ids[i])[0]
    # Train keeps every copy of its instances.
    assert len(split["train"]) == int(np.isin(ids, sorted(groups[0])).sum())
    again = split_by_task(shared, jax.random.key(0), n_valid=7, n_test=5)
    assert all(np.array_equal(again[k], split[k]) for k in split)
    other = split_by_task(shared, jax.random.key(1), n_valid=7, n_test=5)
    assert not np.array_equal(other["test"], split["test"])
    with pytest.raises(ValueError, match="leave none"):
        split_by_task(shared, jax.random.key(0), n_valid=n_instances - 1, n_test=1)


def test_config_is_checked():
    with pytest.raises(ValueError, match="inject_rate"):
        DemoConfig(inject_rate=1.5)
    with pytest.raises(ValueError, match="max_steps"):
        DemoConfig(max_steps=0)


def test_demos_is_a_pytree(demos):
    assert isinstance(demos, Demos)
    assert demos.select(np.arange(5)).n == 5
    assert demos.max_steps == CONFIG.max_steps
