"""The compiled world against the reference CraftingTree built from the same file order."""

import numpy as np

from scope_jax.world.compiled import MAX_INPUTS, SLOT_ITEM, SLOT_TAG
from scope_jax.world.recipes import RecipeBook


def _slots(recipe):
    return [(x.item_tag.name, x.item_tag.item_id is None, x.count) for x in recipe.input_items]


def test_items_tags_and_membership_match_reference(book, ref_tree):
    assert set(book.items) == ref_tree.itemid_set
    assert set(book.tags) == ref_tree.tag_set
    assert book.item_to_tag == ref_tree.item_id_to_tag
    assert (len(book.items), len(book.tags)) == (676, 23)


def test_recipes_match_reference_in_order(book, ref_tree):
    assert list(book.recipes_of) == list(ref_tree.itemid_recipes)
    for item, refs in ref_tree.itemid_recipes.items():
        ours = [book.recipes[k] for k in book.recipes_of[item]]
        assert [r.command for r in ours] == [r.recipe_str for r in refs], item
        for mine, ref in zip(ours, refs, strict=True):
            assert [(i.name, i.is_tag, i.count) for i in mine.inputs] == _slots(ref)
            assert mine.output_count == ref.output_item.count
            assert mine.output_tag == ref.output_item.item_tag.tag
    assert {t: [book.recipes[k].command for k in v] for t, v in book.tag_recipes.items()} == {
        t: [r.recipe_str for r in v] for t, v in ref_tree.tag_recipes.items()
    }
    assert len(book.recipes) == 613 and len(book.recipes_of) == 544


def test_craftable_gettable_depths_and_goals_match_reference(book, ref_tree):
    for item in book.items:
        assert book.is_craftable(item) == ref_tree.is_craftable(item), item
        gettable = (
            not ref_tree.is_craftable(item)
            and not ref_tree.is_tag(item)
            and ref_tree.is_valid_item(item)
        )
        assert book.is_gettable(item) == gettable, item
    reference_goals = [g for g, _ in ref_tree.item_recipes_min_depth(2)]
    for name in list(ref_tree.itemid_recipes) + list(ref_tree.tag_recipes):
        assert book.min_depth[name] == ref_tree.get_min_depth(name), name
    expected = sorted(reference_goals, key=lambda g: -ref_tree.get_min_depth(g))
    assert list(book.goals) == expected
    depths = [book.min_depth[g] for g in book.goals]
    assert len(book.goals) == 397
    assert (depths.count(2), depths.count(3), depths.count(4)) == (274, 112, 11)


def test_tree_recipes_equal_reference_traversal(book):
    # The reference traversal mutates the tree, so each goal gets a fresh one; a sample of
    # goals of every depth keeps this fast.
    from scope_jax.reference import reference_tree

    for goal in book.goals[::40] + book.goals[:3]:
        fresh = reference_tree()
        ref = {r.recipe_str for r in fresh.traverse_recipe_tree(goal, set())}
        assert {book.recipes[k].command for k in book.tree_recipes(goal)} == ref, goal


def test_distractor_pool_holds_every_reference_distractor(book, ref_tree):
    uses = ref_tree.collect_item_uses()
    for goal in book.goals[::25]:
        tree = {book.recipes[k].command for k in book.tree_recipes(goal)}
        possible = set()
        for k in book.tree_recipes(goal):
            for ing in book.recipes[k].inputs:
                possible |= {r.recipe_str for r in uses.get(ing.name, [])}
        assert {book.recipes[k].command for k in book.distractor_pool(goal)} == possible - tree


def test_compiled_arrays_agree_with_book(book, world):
    assert world.n_items == len(book.items) and world.n_goals == 397
    index = {n: k for k, n in enumerate(book.items)}
    for r, recipe in enumerate(book.recipes):
        assert int(world.recipe_output[r]) == index[recipe.output]
        assert int(world.recipe_output_count[r]) == recipe.output_count
        kinds = np.asarray(world.recipe_input_kind[r])
        for j in range(MAX_INPUTS):
            if j < len(recipe.inputs):
                ing = recipe.inputs[j]
                assert kinds[j] == (SLOT_TAG if ing.is_tag else SLOT_ITEM)
                assert int(world.recipe_input_count[r, j]) == ing.count
                names = book.tags if ing.is_tag else book.items
                assert names[int(world.recipe_input_index[r, j])] == ing.name
            else:
                assert kinds[j] == 0
        assert book.commands[int(world.recipe_command[r])] == recipe.command
    assert np.asarray(world.goal_tree).sum(1).max() == 62
    assert world.max_commands == 72


def test_ascending_order_keeps_iron_ingot_from_nuggets():
    # The file order decides which recipe of a cycle survives.
    ascending = RecipeBook(order="ascending")
    descending = RecipeBook(order="descending")
    assert "minecraft:iron_ingot" in ascending.recipes_of
    assert "minecraft:iron_ingot" not in descending.recipes_of
    assert descending.is_gettable("minecraft:iron_ingot")


def test_reference_reset_mutates_its_tree_but_book_does_not(book):
    """Documents the deliberate deviation: after the reference's reset, crafting an item
    'using' the inputs of a descendant's recipe yields the descendant."""
    from scope_jax.reference import reference_env

    ref = reference_env()
    ref.reset(seed=0)
    goal = ref.goal  # purple banner: its list now also holds e.g. the stick recipe
    extended = [r.recipe_str for r in ref.crafting_tree.itemid_recipes[goal]]
    assert len(extended) > len(book.recipes_of[goal])
    ref.inventory = {"minecraft:bamboo": 2}
    obs, *_ = ref.step("craft 1 purple banner using 2 bamboo")
    assert obs == "Crafted 1 minecraft:stick"
    from scope_jax.text.textenv import TextCraftEnv

    env = TextCraftEnv()
    env.reset(seed=0)
    env.step("get 2 bamboo")
    obs, *_ = env.step("craft 1 purple banner using 2 bamboo")
    assert obs.startswith("Could not find a valid recipe")
    assert not RecipeBook().recipes_of[goal] != book.recipes_of[goal]
