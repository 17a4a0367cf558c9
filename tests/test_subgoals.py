"""Subgoal decompositions and completion (scope_jax/data/subgoals.py).

Fixtures: tests/data/appendix_trajectories.json (the paper's Figure 3 and Appendix D
trajectories and subgoal boxes, transcribed) and tests/data/appendix_fdc.txt (the
appendix's f_dc / f_sg code, verbatim).  Expected subgoals below were worked out by hand
from the appendix code, not taken from the implementation.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from scope_jax.data import subgoals as sg
from scope_jax.env.types import ActionKind
from scope_jax.world.compiled import default_book, default_world
from scope_jax.world.recipes import PREFIX, display_name

DATA = Path(__file__).parent / "data"
FIXTURES = {
    t["goal"]: t
    for t in json.loads((DATA / "appendix_trajectories.json").read_text())["trajectories"]
}
APPENDIX_CODE = (DATA / "appendix_fdc.txt").read_text()

# f_dc's output on each appendix trajectory, derived by hand from the appendix code with
# its sets iterated in insertion order.
EXPECTED_LLM = {
    "birch trapdoor": [{"birch logs": 2}, {"birch planks": 6}, {"birch trapdoor": 1}],
    "black terracotta": [
        {"terracotta": 8},
        {"wither rose": 1},
        {"black dye": 1},
        {"black terracotta": 1},
    ],
    "birch button": [{"birch logs": 1}, {"birch planks": 1}, {"birch button": 1}],
    "pink banner": [
        {"bamboo": 2},
        {"pink tulip": 6},
        {"string": 24},
        {"stick": 1},
        {"pink dye": 6},
        {"white wool": 6},
        {"pink wool": 6},
        {"pink banner": 1},
    ],
    "crossbow": [
        {"string": 2},
        {"iron ingot": 2},
        {"bamboo": 8},
        {"warped stems": 1},
        {"stick": 4},
        {"warped planks": 1},
        {"tripwire hook": 1},
        {"crossbow": 1},
    ],
}
# i_k for those subgoals on the env replay of each trajectory (state indices, -1 unreached).
EXPECTED_BOUNDARIES = {
    "birch trapdoor": [2, 4, 5],
    "black terracotta": [1, 2, 3, 4],
    "birch button": [1, 2, 3],
    "pink banner": [23, -1, -1, 24, -1, -1, 24, 25],
    "crossbow": [1, 11, -1, 12, 12, 13, 14, 15],
}
# The trajectories whose printed inventories the true env reproduces.
ENV_CONSISTENT = ("birch trapdoor", "black terracotta", "birch button", "crossbow")
PAD = 32  # every structured test trajectory is padded to this many steps


@pytest.fixture(scope="module")
def book():
    return default_book()


@pytest.fixture(scope="module")
def world():
    return default_world()


class InsertionOrderedSet(dict):
    """The `set` the appendix code gets in these tests: same operations, insertion order."""

    def add(self, value):
        self[value] = None


def appendix_namespace(ordered: bool) -> dict:
    namespace: dict = {"__name__": "appendix_fdc"}
    if ordered:
        namespace["set"] = InsertionOrderedSet
    exec(APPENDIX_CODE, namespace)  # noqa: S102 - the paper's code, run as printed
    return namespace


def paper_lines(goal: str) -> list[str]:
    """The trajectory as the paper prints it: 'action, {state}'."""
    return [
        s["action"] if s["state"] is None else f"{s['action']}, {s['state']}"
        for s in FIXTURES[goal]["steps"]
    ]


def item_index(book, name: str) -> int:
    """The action's name index: an item, a tag as n_items + tag, -1 if unknown."""
    item_id = PREFIX + name.replace(" ", "_")
    if item_id in book.items:
        return book.items.index(item_id)
    if item_id in book.tags:
        return len(book.items) + book.tags.index(item_id)
    return -1


def structured(book, world, goal: str, actions: list[str], with_count=True, replay=True):
    """Text actions -> a structured `Trajectory`, padded to at least PAD steps (names mapped
    with the book; tags as n_items + tag, unknown names -1), with inventory and validity
    from the env."""
    n = len(actions)
    steps = max(PAD, n)
    kind = np.full(steps, ActionKind.UNPARSEABLE, np.int32)
    item = np.full(steps, -1, np.int32)
    count = np.zeros(steps, np.int32)
    inputs = np.full((steps, 5), -1, np.int32)
    input_counts = np.zeros((steps, 5), np.int32)
    n_inputs = np.zeros(steps, np.int32)
    for t, line in enumerate(actions):
        action = sg.parse_action_line(line)
        if action["kind"] == "get":
            kind[t], item[t], count[t] = (
                ActionKind.GET,
                item_index(book, action["item"]),
                action["qty"],
            )
        elif action["kind"] == "craft":
            kind[t], item[t] = ActionKind.CRAFT, item_index(book, action["out_item"])
            count[t] = action["out_qty"]
            n_inputs[t] = len(action["ing"])
            for j, (qty, name) in enumerate(action["ing"]):
                inputs[t, j], input_counts[t, j] = item_index(book, name), qty
    trajectory = sg.Trajectory(
        goal=item_index(book, goal),
        kind=kind,
        item=item,
        inputs=inputs,
        input_counts=input_counts,
        n_inputs=n_inputs,
        valid=np.zeros(steps, bool),
        length=n,
        count=count,
    )
    if replay:
        counts, valid = sg.replay_inventory(world, trajectory)
        trajectory = sg.Trajectory(**{**vars(trajectory), "counts": counts, "valid": valid})
    if not with_count:
        trajectory = sg.Trajectory(**{**vars(trajectory), "count": None})
    return trajectory


def fixture_trajectory(book, world, goal):
    return structured(book, world, goal, [s["action"] for s in FIXTURES[goal]["steps"]])


def as_dicts(book, rows) -> list[dict]:
    """Count vectors -> the appendix's dict form (display names)."""
    out = []
    for row in np.asarray(rows):
        (nonzero,) = np.nonzero(row)
        out.append({display_name(book.items[i]): int(row[i]) for i in nonzero})
    return out


def synthetic_lines(book, goal_id: str, rng: np.random.Generator) -> list[str]:
    """Craft lines from a task's commands (tree + a few distractors, some repeated, some
    tag slots written as a member item, as the planner does), and a few gets, shuffled."""
    tree = list(book.tree_recipes(goal_id))
    pool = list(book.distractor_pool(goal_id))
    picked = tree + list(rng.choice(pool, size=min(len(pool), 3), replace=False)) if pool else tree
    picked += list(rng.choice(picked, size=2))
    lines = []
    for r in picked:
        recipe = book.recipes[r]
        parts = []
        for ing in recipe.inputs:
            name = ing.name
            if ing.is_tag and rng.random() < 0.5:
                name = book.members(name)[0]
            parts.append(f"{ing.count} {display_name(name)}")
        lines.append(
            f"craft {recipe.output_count} {display_name(recipe.output)} using {', '.join(parts)}"
        )
    lines += [f"get {rng.integers(1, 9)} {display_name(n)}" for n in rng.choice(book.items, 3)]
    rng.shuffle(lines)
    return lines


# ----------------------------------------------------------------------------- text form


@pytest.mark.parametrize("goal", list(EXPECTED_LLM))
def test_text_f_dc_on_appendix_trajectories(goal):
    assert sg.infer_subgoals_from_trajectory(goal, paper_lines(goal)) == EXPECTED_LLM[goal]


@pytest.mark.parametrize("goal", list(EXPECTED_LLM))
def test_text_f_dc_is_the_verbatim_code_with_ordered_sets(goal):
    verbatim = appendix_namespace(ordered=True)["infer_subgoals_from_trajectory"]
    assert sg.infer_subgoals_from_trajectory(goal, paper_lines(goal)) == verbatim(
        goal, paper_lines(goal)
    )


def test_text_f_dc_is_the_verbatim_code_on_task_commands(book):
    ordered = appendix_namespace(ordered=True)["infer_subgoals_from_trajectory"]
    plain = appendix_namespace(ordered=False)["infer_subgoals_from_trajectory"]
    rng = np.random.default_rng(0)
    for goal_id in book.goals:
        goal = display_name(goal_id)
        lines = synthetic_lines(book, goal_id, rng)
        ours = sg.infer_subgoals_from_trajectory(goal, lines)
        assert ours == ordered(goal, lines), goal
        # With real sets the code returns the same subgoals, in some order.
        assert sorted(map(str, plain(goal, lines))) == sorted(map(str, ours)), goal


def test_figure3_differs_from_code_in_birch_logs_only():
    code = sg.infer_subgoals_from_trajectory("birch trapdoor", paper_lines("birch trapdoor"))
    figure3 = FIXTURES["birch trapdoor"]["llm_box"]
    assert code != figure3
    assert [list(d) for d in code] == [list(d) for d in figure3]  # same items, same order
    # 1 trapdoor needs ceil(1/2) crafts * 6 planks = 6 planks = ceil(6/4) = 2 crafts of 1 log
    assert code[0] == {"birch logs": 2} and figure3[0] == {"birch logs": 1}
    assert code[1:] == figure3[1:]


def test_paper_llm_boxes_versus_code():
    """Where the other LLM-generated boxes of the paper differ from what the code returns:
    (subgoals only the code has, subgoals only the box has)."""
    expected = {
        "black terracotta": (
            {("wither rose", 1), ("black terracotta", 1)},
            {("black terracotta", 8)},
        ),
        "birch button": (set(), set()),
        "crossbow": ({("bamboo", 8), ("warped stems", 1)}, set()),
    }
    for goal, (only_code, only_box) in expected.items():
        code = {next(iter(d.items())) for d in EXPECTED_LLM[goal]}
        box = {next(iter(d.items())) for d in FIXTURES[goal]["llm_box"]}
        assert (code - box, box - code) == (only_code, only_box), goal
    # GPT-5's hand-written answer for the pink banner leaves out every base item.
    code = {next(iter(d.items())) for d in EXPECTED_LLM["pink banner"]}
    answer = {next(iter(d.items())) for d in FIXTURES["pink banner"]["llm_answer"]}
    assert code - answer == {("bamboo", 2), ("pink tulip", 6), ("string", 24)}
    assert answer <= code


def run_python(code: str, hash_seed: int, *args: str) -> str:
    env = {**os.environ, "PYTHONHASHSEED": str(hash_seed), "JAX_PLATFORMS": "cpu"}
    out = subprocess.run(
        [sys.executable, "-c", code, *args], env=env, capture_output=True, text=True, check=True
    )
    return out.stdout


def test_verbatim_code_order_depends_on_hashing_but_ours_does_not():
    """The appendix code's order changes with string hashing; ours, and the remapping, are
    the same in every process."""
    lines = json.dumps(paper_lines("pink banner"))
    verbatim = (
        "import sys, json\n"
        f"ns = {{}}\nexec(open({str(DATA / 'appendix_fdc.txt')!r}).read(), ns)\n"
        "f = ns['infer_subgoals_from_trajectory']\n"
        "print(json.dumps(f('pink banner', json.loads(sys.argv[1]))))"
    )
    assert len({run_python(verbatim, seed, lines) for seed in range(8)}) > 1
    ours = (
        "import sys, json\n"
        "from scope_jax.data import subgoals as sg\n"
        "f = sg.infer_subgoals_from_trajectory\n"
        "print(json.dumps(f('pink banner', json.loads(sys.argv[1]))))\n"
        "print(sg.remap_permutation(676, 0.25).tolist())"
    )
    outputs = {run_python(ours, seed, lines) for seed in (0, 1)}
    assert len(outputs) == 1
    text, permutation = outputs.pop().splitlines()
    assert json.loads(text) == EXPECTED_LLM["pink banner"]
    assert json.loads(permutation) == sg.remap_permutation(676, 0.25).tolist()


def test_text_parse_of_paper_lines():
    assert sg.parse_action_line(
        "craft 8 black terracotta using 8 terracotta, 1 black dye, {'a': 1}"
    ) == {
        "kind": "craft",
        "out_qty": 8,
        "out_item": "black terracotta",
        "ing": [(8, "terracotta"), (1, "black dye")],
    }
    assert sg.parse_action_line("get 2 birch logs, {'birch logs': 2}") == {
        "kind": "get",
        "qty": 2,
        "item": "birch logs",
    }
    assert sg.parse_action_line("inventory") == {"kind": None}


def test_goal_without_craft_gives_the_goal_only():
    assert sg.infer_subgoals_from_trajectory("crossbow", ["get 2 string"]) == [{"crossbow": 1}]


def test_recipe_cycle_is_refused_with_the_cycle_named():
    lines = ["craft 9 iron nugget using 1 iron ingot", "craft 1 iron ingot using 9 iron nugget"]
    with pytest.raises(ValueError, match="iron ingot <- iron nugget <- iron ingot"):
        sg.infer_subgoals_from_trajectory("iron ingot", lines)


# ----------------------------------------------------------------------- structured form


@pytest.mark.parametrize("goal", list(EXPECTED_LLM))
def test_structured_f_dc_agrees_with_text(book, world, goal):
    trajectory = fixture_trajectory(book, world, goal)
    rows = sg.f_dc(trajectory, world)
    assert rows.shape == (len(EXPECTED_LLM[goal]), world.n_items)
    assert as_dicts(book, rows) == EXPECTED_LLM[goal]
    # Without the written counts, the output counts come from the matching recipes.
    no_count = sg.Trajectory(**{**vars(trajectory), "count": None})
    np.testing.assert_array_equal(sg.f_dc(no_count, world), rows)


def test_structured_f_dc_agrees_with_text_on_task_commands(book, world):
    """Every goal, commands written as tasks list them ('2 planks': a tag, n_items + tag in
    the structured action) or with a member item; tag subgoals have no count vector."""
    rng = np.random.default_rng(1)
    tag_names = {display_name(t) for t in book.tags}
    saw_tag_subgoal = False
    for goal_id in book.goals:
        goal = display_name(goal_id)
        lines = synthetic_lines(book, goal_id, rng)
        text = sg.infer_subgoals_from_trajectory(goal, lines)
        items_only = [d for d in text if next(iter(d)) not in tag_names]
        saw_tag_subgoal |= len(items_only) < len(text)
        trajectory = structured(book, world, goal, lines, replay=False)
        assert as_dicts(book, sg.f_dc(trajectory, world)) == items_only, goal
        no_count = sg.Trajectory(**{**vars(trajectory), "count": None})
        assert as_dicts(book, sg.f_dc(no_count, world)) == items_only, goal
    assert saw_tag_subgoal


def test_tag_input_resolves_to_its_tag(book, world):
    # The task command (tag 'planks') comes last, so it is the hook's recipe, as in the text.
    lines = [
        "craft 4 warped planks using 1 warped stems",
        "craft 2 tripwire hook using 1 stick, 1 iron ingot, 1 warped planks",
        "craft 2 tripwire hook using 1 planks, 1 stick, 1 iron ingot",
        "craft 1 stick using 2 bamboo",
    ]
    text = sg.infer_subgoals_from_trajectory("tripwire hook", lines)
    assert text == [
        {"planks": 1},
        {"iron ingot": 1},
        {"bamboo": 2},
        {"stick": 1},
        {"tripwire hook": 1},
    ]
    trajectory = structured(book, world, "tripwire hook", lines, replay=False)
    assert trajectory.inputs[2, 0] == len(book.items) + book.tags.index("minecraft:planks")
    assert as_dicts(book, sg.f_dc(trajectory, world)) == text[1:]


def test_tag_written_in_two_crafts_is_one_node(book, world):
    # 'planks' feeds the hook and, two levels down, the chest.  As one node it is a single
    # Kahn source popped first, which frees the chest before the iron ingot; two separate
    # nodes would free the iron ingot first.
    lines = [
        "craft 2 tripwire hook using 1 planks, 1 stick, 1 iron ingot",
        "craft 1 iron ingot using 9 iron nugget",
        "craft 4 stick using 1 chest",
        "craft 1 chest using 8 planks",
    ]
    text = sg.infer_subgoals_from_trajectory("tripwire hook", lines)
    assert text == [
        {"planks": 9},
        {"iron nugget": 9},
        {"chest": 1},
        {"iron ingot": 1},
        {"stick": 1},
        {"tripwire hook": 1},
    ]
    trajectory = structured(book, world, "tripwire hook", lines, replay=False)
    assert as_dicts(book, sg.f_dc(trajectory, world)) == text[1:]


def test_structured_f_dc_reads_failed_crafts_and_ignores_padding(book, world):
    trajectory = fixture_trajectory(book, world, "crossbow")
    assert not trajectory.valid[3]  # craft 4 spruce planks using 1 spruce logs
    pad = 7
    padded = sg.Trajectory(
        goal=trajectory.goal,
        kind=np.concatenate([trajectory.kind, np.full(pad, ActionKind.CRAFT)]),
        item=np.concatenate([trajectory.item, np.full(pad, trajectory.goal)]),  # junk crafts
        inputs=np.concatenate([trajectory.inputs, np.zeros((pad, 5), np.int32)]),
        input_counts=np.concatenate([trajectory.input_counts, np.ones((pad, 5), np.int32)]),
        n_inputs=np.concatenate([trajectory.n_inputs, np.ones(pad, np.int32)]),
        valid=np.concatenate([trajectory.valid, np.zeros(pad, bool)]),
        length=trajectory.length,
        count=np.concatenate([trajectory.count, np.ones(pad, np.int32)]),
        counts=np.concatenate([trajectory.counts, np.zeros((pad, world.n_items), np.int32)]),
    )
    np.testing.assert_array_equal(sg.f_dc(padded, world), sg.f_dc(trajectory, world))
    # A failed craft line still defines its item's recipe (the text code has no validity).
    lines = ["craft 3 stick using 1 bamboo", "craft 1 crossbow using 2 string, 3 stick"]
    failed = structured(book, world, "crossbow", lines)
    assert not failed.valid.any()
    assert as_dicts(book, sg.f_dc(failed, world)) == [
        {"string": 2},
        {"bamboo": 1},
        {"stick": 3},
        {"crossbow": 1},
    ]


def test_structured_f_dc_is_deterministic(book, world):
    trajectory = fixture_trajectory(book, world, "pink banner")
    first = sg.f_dc(trajectory, world)
    for _ in range(3):
        np.testing.assert_array_equal(sg.f_dc(trajectory, world), first)


# ------------------------------------------------------------------ completion, boundaries


def test_f_sg_appendix_examples_text_and_arrays(book):
    current = {"pink wool": 6, "stick": 0}
    cases = [({"pink wool": 6}, 1), ({"stick": 1}, 0), ({"pink banner": 1}, 0)]
    n = len(book.items)

    def vector(d):
        v = np.zeros(n, np.int32)
        for name, c in d.items():
            v[item_index(book, name)] = c
        return v

    for subgoal, expected in cases:
        assert sg.subgoal_achieved(current, subgoal) == expected
        assert bool(sg.f_sg(vector(current), vector(subgoal))) == bool(expected)
    assert sg.subgoal_achieved({"pink banner": 1}, {"pink banner": 1}) == 1
    verbatim = appendix_namespace(ordered=False)["subgoal_achieved"]
    for subgoal, _ in cases:
        assert verbatim(current, subgoal) == sg.subgoal_achieved(current, subgoal)


def test_f_sg_jit_vmap_and_rules():
    counts = jnp.array([[2, 0, 5], [3, 1, 0], [0, 0, 0]], jnp.int32)
    subgoal = jnp.array([3, 0, 1], jnp.int32)
    expected = np.array([False, False, False])
    np.testing.assert_array_equal(jax.jit(jax.vmap(sg.f_sg, (0, None)))(counts, subgoal), expected)
    np.testing.assert_array_equal(sg.f_sg(counts, jnp.array([2, 0, 0])), [True, True, False])
    # Presence: holds >= 1 of each named item, whatever the count asked.
    np.testing.assert_array_equal(sg.f_sg_presence(counts, subgoal), [True, False, False])
    np.testing.assert_array_equal(jax.jit(sg.f_sg_presence)(counts, subgoal), [True, False, False])
    # The empty subgoal holds everywhere; batches of subgoals broadcast.
    assert bool(sg.f_sg(counts[2], jnp.zeros(3, jnp.int32)))
    pairwise = jax.vmap(jax.vmap(sg.f_sg, (None, 0)), (0, None))(counts, counts)
    np.testing.assert_array_equal(np.diag(np.asarray(pairwise)), [True] * 3)
    assert sg.completion_fn("presence") is sg.f_sg_presence
    with pytest.raises(ValueError, match="valid: \\['count', 'presence'\\]"):
        sg.completion_fn("exact")


@pytest.mark.parametrize("goal", list(EXPECTED_BOUNDARIES))
def test_boundaries_are_first_achievements_after_the_previous(book, world, goal):
    trajectory = fixture_trajectory(book, world, goal)
    decomposition = sg.decompose("llm", trajectory, world)
    assert decomposition.boundaries.tolist() == EXPECTED_BOUNDARIES[goal]
    states = jnp.asarray(trajectory.states())
    start = 0
    for subgoal, boundary in zip(decomposition.subgoals, decomposition.boundaries, strict=True):
        reached = np.asarray(jax.vmap(sg.f_sg, (0, None))(states, subgoal))
        if boundary < 0:
            assert not reached[start:].any()
            continue
        assert reached[boundary] and not reached[start:boundary].any()
        start = boundary
    assert decomposition.boundaries[-1] == trajectory.length  # the goal is crafted last


def test_boundaries_presence_rule():
    states = np.array([[0, 0], [1, 0], [1, 2], [0, 3]])
    subgoals = np.array([[3, 0], [0, 5], [1, 1]])
    assert sg.subgoal_boundaries(states, subgoals, "presence").tolist() == [1, 2, 2]
    assert sg.subgoal_boundaries(states, subgoals, "count").tolist() == [-1, -1, 2]


# ----------------------------------------------------------------------------- variants


@pytest.mark.parametrize("goal", ENV_CONSISTENT)
def test_replay_reproduces_the_paper_inventories(book, world, goal):
    trajectory = fixture_trajectory(book, world, goal)
    printed = [s["state"] for s in FIXTURES[goal]["steps"]]
    assert as_dicts(book, trajectory.counts[1 : trajectory.length + 1]) == [
        {k: v for k, v in state.items() if v} for state in printed
    ]


def test_pink_banner_prints_two_steps_the_env_refuses(book, world):
    trajectory = fixture_trajectory(book, world, "pink banner")
    failed = [
        FIXTURES["pink banner"]["steps"][t]["action"]
        for t in np.flatnonzero(~trajectory.valid[: trajectory.length])
    ]
    assert failed == ["get 3 bone meal", "craft 4 birch planks using 1 birch logs"]


@pytest.mark.parametrize("goal", ENV_CONSISTENT)
def test_hand_subgoals_are_the_paper_boxes(book, world, goal):
    decomposition = sg.decompose("hand", fixture_trajectory(book, world, goal), world)
    assert as_dicts(book, decomposition.subgoals) == FIXTURES[goal]["hand_box"]
    assert decomposition.completion == "count"


def test_hand_subgoals_pink_banner(book, world):
    trajectory = fixture_trajectory(book, world, "pink banner")
    decomposition = sg.decompose("hand", trajectory, world)
    crafts = (trajectory.kind == ActionKind.CRAFT) & trajectory.valid
    assert decomposition.n_subgoals == crafts.sum() == 20
    assert as_dicts(book, decomposition.subgoals[-1:]) == [{"pink banner": 1}]
    assert decomposition.subgoals[-1, trajectory.goal] == 1
    # Each hand subgoal is reached exactly after its craft.
    assert decomposition.boundaries.tolist() == (np.flatnonzero(crafts) + 1).tolist()


def test_hand_subgoals_need_the_goal_crafted(book, world):
    trajectory = structured(
        book, world, "birch button", ["get 1 birch logs", "craft 4 birch planks using 1 birch logs"]
    )
    with pytest.raises(ValueError, match="does not leave goal item"):
        sg.decompose("hand", trajectory, world)


def test_noqty_and_flat(book, world):
    trajectory = fixture_trajectory(book, world, "crossbow")
    llm = sg.decompose("llm", trajectory, world)
    noqty = sg.decompose("noqty", trajectory, world)
    np.testing.assert_array_equal(noqty.subgoals, (llm.subgoals > 0).astype(np.int32))
    assert noqty.completion == "presence"
    # {bamboo: 8} is never held at once, but bamboo is held: reached under no-quantity.
    assert noqty.boundaries.tolist() == [1, 8, 9, 12, 12, 13, 14, 15]
    flat = sg.decompose("flat", trajectory, world)
    assert as_dicts(book, flat.subgoals) == [{"crossbow": 1}]
    assert flat.boundaries.tolist() == [trajectory.length]


def test_remapping_is_fixed_by_seed_and_moves_proportion_p():
    n = 676
    for p in (0.25, 0.5, 1.0):
        perm = sg.remap_permutation(n, p)
        assert sorted(perm.tolist()) == list(range(n))
        assert int(np.sum(perm != np.arange(n))) == round(p * n)
        np.testing.assert_array_equal(perm, sg.remap_permutation(n, p, seed=sg.REMAP_SEED))
        assert not np.array_equal(perm, sg.remap_permutation(n, p, seed=1))
    np.testing.assert_array_equal(sg.remap_permutation(n, 0.0), np.arange(n))
    with pytest.raises(ValueError, match="in \\[0, 1\\]"):
        sg.remap_permutation(n, 1.5)


@pytest.mark.parametrize("p", (0.25, 0.5, 1.0))
def test_remapped_variant_shows_remapped_names_and_checks_true_ones(book, world, p):
    trajectory = fixture_trajectory(book, world, "pink banner")
    llm = sg.decompose("llm", trajectory, world)
    remapped = sg.decompose(f"remap-{p}", trajectory, world)
    perm = sg.remap_permutation(world.n_items, p)
    np.testing.assert_array_equal(remapped.subgoals, llm.subgoals)
    np.testing.assert_array_equal(remapped.boundaries, llm.boundaries)
    np.testing.assert_array_equal(np.asarray(sg.unmap_counts(remapped.shown, perm)), llm.subgoals)
    for true_row, shown_row in zip(remapped.subgoals, remapped.shown, strict=True):
        (item,) = np.flatnonzero(true_row)
        assert shown_row[perm[item]] == true_row[item]
        assert (shown_row != true_row).any() == (perm[item] != item)
    if p == 1.0:
        assert (remapped.shown != remapped.subgoals).any(axis=1).all()
    # The manager's proposals are unmapped the same way before completion is checked.
    mapping = sg.shown_to_true(f"remap-{p}", world.n_items)
    for true_row, shown_row in zip(remapped.subgoals, remapped.shown, strict=True):
        unmapped = np.zeros_like(shown_row)
        np.add.at(unmapped, mapping, shown_row)
        np.testing.assert_array_equal(unmapped, true_row)
    assert sg.shown_to_true("llm", world.n_items) is None


def test_registry_names_and_unknown_name(book, world):
    assert set(sg.DECOMPOSITIONS) == {
        "llm",
        "hand",
        "noqty",
        "flat",
        "remap-0.25",
        "remap-0.5",
        "remap-1.0",
    }
    trajectory = fixture_trajectory(book, world, "birch button")
    for name in sg.DECOMPOSITIONS:
        decomposition = sg.decompose(name, trajectory, world)
        assert decomposition.name == name
        assert decomposition.subgoals.shape[1] == world.n_items
        assert decomposition.shown.shape == decomposition.subgoals.shape
        assert decomposition.boundaries.shape == (decomposition.n_subgoals,)
    with pytest.raises(ValueError, match="unknown decomposition 'llm2'; valid: llm, hand, noqty"):
        sg.decompose("llm2", trajectory, world)


# ------------------------------------------------------------------------ helpers, errors


def test_pad_sparse_dense_roundtrip(book, world):
    decomposition = sg.decompose("hand", fixture_trajectory(book, world, "crossbow"), world)
    padded, k = sg.pad_subgoals(decomposition.subgoals, 10)
    assert k == 7 and padded.shape == (10, world.n_items) and not padded[k:].any()
    items, counts = sg.sparse_subgoals(padded, max_entries=5)
    assert items[5].tolist() == sorted(items[5].tolist())
    dense = jax.jit(sg.dense_subgoals, static_argnums=2)(items, counts, world.n_items)
    np.testing.assert_array_equal(np.asarray(dense), padded)
    with pytest.raises(ValueError, match="do not fit max_subgoals = 3"):
        sg.pad_subgoals(decomposition.subgoals, 3)
    with pytest.raises(ValueError, match="subgoal 5 names 5 items, more than max_entries = 4"):
        sg.sparse_subgoals(decomposition.subgoals, 4)


def test_trajectory_validation_names_the_field():
    good = dict(
        goal=0,
        kind=np.zeros(3),
        item=np.zeros(3),
        inputs=np.zeros((3, 5)),
        input_counts=np.zeros((3, 5)),
        n_inputs=np.zeros(3),
        valid=np.zeros(3, bool),
        length=3,
    )
    sg.Trajectory(**good)
    bad = [
        ({"item": np.zeros(4)}, "item must have shape \\[3\\]"),
        ({"input_counts": np.zeros((3, 4))}, "inputs \\(3, 5\\) and input_counts \\(3, 4\\)"),
        ({"length": 4}, "length 4 outside \\[0, 3\\]"),
        ({"n_inputs": np.full(3, 6)}, "n_inputs must lie in \\[0, 5\\]"),
        ({"counts": np.zeros((3, 2))}, "counts must have shape \\[>= length \\+ 1 = 4"),
        ({"goal": -1}, "goal must be an item index"),
    ]
    for change, message in bad:
        with pytest.raises(ValueError, match=message):
            sg.Trajectory(**{**good, **change})
    with pytest.raises(ValueError, match="no `counts`"):
        sg.hand_subgoals(sg.Trajectory(**good))


def test_out_of_world_indices_are_errors(book, world):
    trajectory = fixture_trajectory(book, world, "birch button")
    for name in ("llm", "hand", "flat"):
        with pytest.raises(ValueError, match="goal 9999 is not an item index"):
            sg.decompose(name, sg.Trajectory(**{**vars(trajectory), "goal": 9999}), world)
    inputs = trajectory.inputs.copy()
    inputs[1, 0] = world.n_items + 23  # past the last tag (name indices: items, then tags)
    with pytest.raises(ValueError, match="step 1: craft names an index >= 699"):
        sg.f_dc(sg.Trajectory(**{**vars(trajectory), "inputs": inputs}), world)


def test_count_free_craft_without_recipe_is_an_error(book, world):
    trajectory = structured(
        book, world, "crossbow", ["craft 1 crossbow using 2 string"], with_count=False
    )
    with pytest.raises(ValueError, match="step 0: the craft of item .* fits none of its recipes"):
        sg.f_dc(trajectory, world)
