"""A realistic, adversarial stream of typed actions for a task.

Used by the differential fuzz test (TextCraftEnv against the reference) and by the
throughput benchmark (the same kind of stream on both sides). It mixes what agents and
people type: valid and invalid gets, crafts exactly as commanded (tag slots filled with
a member), wrong counts, missing items, extra inputs, tag names, unknown words,
`inventory`, formatting variants the reference accepts (`oak_logs`, `007`, no output
count) and plain garbage.
"""

from __future__ import annotations

import random

from scope_jax.world.recipes import Recipe, RecipeBook, display_name

GARBAGE = [
    "",
    "craft",
    "craft using",
    "craft 1 stick using",
    "craft 1 stick using ",
    "craft 1 stick using 2",
    "craft 1 stick using , ",
    "craft 1 stick using 2 oak planks,",
    "craft 1 stick using 2 oak planks,, 1 x",
    "craft  using 1 oak logs",
    "craft 4 using 1 oak logs",
    "craft using using 1 oak logs",
    "get",
    "get oak logs",
    "get 5",
    "get 5 ",
    "get -1 oak logs",
    "get 1.5 oak logs",
    "inventoryx",
    "inventory please",
    "Inventory",
    "look around",
    "get 3 oak logs please",
    "craft 1 crafting table using 4 planks using 1 x",
    "craft 1 a using 1 b using 1 c",
    "craft 1 x's using 1 oak logs",
    "12345",
    "get 0 stick",
    "craft 0 stick using 0 oak planks",
    "craft 1 stick using 99999999999 oak planks",
]


class ActionMix:
    def __init__(self, book: RecipeBook, rng: random.Random):
        self.book = book
        self.rng = rng
        self.gettable = [i for i in book.items if book.is_gettable(i)]
        self.craftable = list(book.recipes_of)

    def _member(self, tag: str) -> str:
        members = self.book.members(tag) or (tag,)
        return self.rng.choice(members)

    def _filled(self, recipe: Recipe) -> list[tuple[int, str]]:
        """The recipe's inputs with each tag slot written as a member item."""
        return [
            (ing.count, self._member(ing.name) if ing.is_tag else ing.name) for ing in recipe.inputs
        ]

    @staticmethod
    def _craft(count: int, output: str, inputs) -> str:
        written = ", ".join(f"{c} {display_name(n)}" for c, n in inputs)
        return f"craft {count} {display_name(output)} using {written}"

    def actions(self, commands: list[str], n: int) -> list[str]:
        """`n` actions for a task with these command strings."""
        rng = self.rng
        recipes = [
            self.book.recipes[self.book.recipes_of_command[c]]
            for c in commands
            if c in self.book.recipes_of_command
        ]
        named = sorted(
            {ing.name for r in recipes for ing in r.inputs} | {r.output for r in recipes}
        )
        out: list[str] = []
        while len(out) < n:
            roll = rng.random()
            recipe = rng.choice(recipes) if recipes else None
            if roll < 0.25 and recipe:  # gather the inputs of a command, then craft it
                filled = self._filled(recipe)
                for count, name in filled:
                    out.append(f"get {count * rng.choice([1, 1, 2])} {display_name(name)}")
                out.append(self._craft(recipe.output_count, recipe.output, filled))
            elif roll < 0.35 and recipe:  # the command exactly as listed (tags as tags)
                out.append(recipe.command)
            elif roll < 0.45 and recipe:  # wrong count in one input
                filled = self._filled(recipe)
                k = rng.randrange(len(filled))
                filled[k] = (filled[k][0] + rng.choice([-1, 1, 2]), filled[k][1])
                out.append(self._craft(recipe.output_count, recipe.output, filled))
            elif roll < 0.5 and recipe:  # an extra input
                filled = self._filled(recipe) + [(1, rng.choice(named))]
                out.append(self._craft(recipe.output_count, recipe.output, filled))
            elif roll < 0.55 and recipe:  # a missing input
                filled = self._filled(recipe)
                if len(filled) > 1:
                    filled.pop(rng.randrange(len(filled)))
                out.append(self._craft(rng.randint(1, 9), recipe.output, filled))
            elif roll < 0.6 and recipe:  # formatting variants the reference accepts
                filled = self._filled(recipe)
                variant = rng.randrange(3)
                if variant == 0:
                    text = self._craft(recipe.output_count, recipe.output, filled)
                    out.append(text.replace(" ", "_").replace("craft_", "craft ", 1))
                elif variant == 1:
                    written = ", ".join(f"{c} {display_name(n)}" for c, n in filled)
                    out.append(f"craft {display_name(recipe.output)} using {written}")
                else:
                    count, name = filled[0]
                    out.append(f"get 00{count} {display_name(name).replace(' ', '_')}")
            elif roll < 0.72:  # gets of anything named: valid, craftable, tags
                name = rng.choice(named) if named else rng.choice(self.gettable)
                out.append(f"get {rng.randint(0, 12)} {display_name(name)}")
            elif roll < 0.77:
                out.append(f"get {rng.randint(1, 5)} {display_name(rng.choice(self.gettable))}")
            elif roll < 0.84:
                out.append("inventory")
            elif roll < 0.9:  # unknown words in otherwise good actions
                word = rng.choice(["planck", "oak", "wooden", "xyzzy", "Stick", "logs"])
                out.append(f"get {rng.randint(1, 4)} {word} {rng.choice(['logs', 'ingot', ''])}")
            elif roll < 0.94:  # a random craft of a random item out of the task
                other = self.book.recipes[rng.randrange(len(self.book.recipes))]
                out.append(self._craft(other.output_count, other.output, self._filled(other)))
            else:
                out.append(rng.choice(GARBAGE))
        return out[:n]
