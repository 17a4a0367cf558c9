"""Training corpora from a stored dataset: Φ, Φ0 and the autoencoder's texts.

All three are dicts of numpy arrays with fixed trailing shapes, rendered in JAX with
`scope_jax.text.render` from the stored structured arrays (`scope_jax.data.types`);
inventories are replayed in the true env (`build.replay_states`).

**Φ = {(s, a, g̃, I)}**, one example per recorded step t of a trajectory:
  `state_prev` (s_{t-1}; the empty inventory at t = 0) and `state` (s_t): the two past
  states of the agents' context; `action` (a_t, `render_action`; an injected task command
  is rendered from the command's own tokens, `render_command`, so a tag input reads as the
  tag, as written); `subgoal` (tokens of g̃ as the agents *see* it: remapped under
  remap-p) with `subgoal_items` / `subgoal_counts` (the *true* subgoal, sparse, what
  completion is checked on); `commands` (task command ids, -1 padded), `goal` (item
  index), `valid`, `injected`, and where it comes from (`trajectory`, `t`,
  `subgoal_index`).  Default: every step, invalid ones included: the paper imitates the
  suboptimal demonstrations as they are; `valid_only=True` keeps only valid actions.

**Φ0 = {(s_{i_{k-1}}, g̃_k, g, I)}**, one example per reached subgoal k: the two states at
  the subtrajectory's start, the subgoal (shown tokens + true sparse), `goal` and its
  tokens, `commands`, `start` (i_{k-1}), `end` (i_k), `last` (k is the final subgoal).

**Unreached subgoals.**  The paper's subtrajectories (eq. def_subtraj) end where
f_sg(s_{i_k}, g̃_k) = 1.  `f_dc`'s cumulative totals are often never held at once (the
first planks are crafted into sticks before the rest are made): such a subgoal has no
i_k (boundary -1).  Rule: a never-reached subgoal is dropped; its steps belong to the
next *reached* subgoal's subtrajectory (boundaries are searched on from the last reached
one, so the reached ones are non-decreasing, and the last subgoal, the goal, is always
reached at the trajectory's end: every step gets a subgoal).  `build.subgoal_stats`
reports how many were dropped.  A reached subgoal whose boundary equals the previous one
(already held when the previous was reached) has no steps in Φ but is kept in Φ0 (the
manager proposes it, the employee is done at once); `drop_empty=True` removes it.

**Text corpus** (`text_corpus`): every distinct text the agents see — inventories (the
states of the split's trajectories, the empty one left out), the shown subgoals of each
stored decomposition, the goals' names (all of the world's goals), the actions taken, and
each of the world's commands — as one token array with a seeded held-out share.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from scope_jax.data.build import replay_states
from scope_jax.data.subgoals import dense_subgoals
from scope_jax.data.types import Split, shown_items
from scope_jax.env.types import Action, ActionKind
from scope_jax.text.render import render_action, render_command, render_counts, render_goal
from scope_jax.text.tokenizer import MAX_NUMBER, Tables

STATE_LENGTH = 64  # an inventory of k items takes <= 7k - 1 tokens; the data hold <= ~8
ACTION_LENGTH = 30  # L of the paper's action texts; the longest command is 22 tokens
SUBGOAL_LENGTH = 64  # hand subgoals are inventories
GOAL_LENGTH = 8  # a name is at most MAX_NAME_WORDS = 5 words
CORPUS_KINDS = ("inventory", "subgoal", "goal", "action", "command")


def _defaults(world, tokenizer):
    from scope_jax.text.tokenizer import default_tokenizer
    from scope_jax.world.compiled import default_world

    return (
        default_world() if world is None else world,
        default_tokenizer() if tokenizer is None else tokenizer,
    )


def _counts_need(tables: Tables, counts):
    """Tokens `render_counts` needs for a count vector (-1 if a count exceeds MAX_NUMBER,
    which would render as a bare <num>)."""
    held = counts > 0
    need = jnp.sum(jnp.where(held, tables.name_length[: counts.shape[-1]] + 2, 0), -1) - 1
    return jnp.where(jnp.any(counts > MAX_NUMBER, -1), 1 << 20, jnp.maximum(need, 0))


@functools.partial(jax.jit, static_argnames=("state_length", "action_length"))
def _render_steps(
    tables: Tables,
    states,
    kind,
    item,
    count,
    inputs,
    input_counts,
    n_inputs,
    command,
    state_length: int,
    action_length: int,
):
    """State tokens [B, T + 1, Ls] and action tokens [B, T, La], with the longest need."""
    state_tokens = jax.vmap(jax.vmap(lambda c: render_counts(tables, c, state_length)))(states)
    state_need = jnp.max(_counts_need(tables, states))

    def one_action(k, it, c, ins, cnts, n, cmd):
        action = Action(
            kind=k,
            item=it,
            count=c,
            inputs=ins,
            input_counts=cnts,
            n_inputs=n,
            bad_input=jnp.int32(-1),
        )
        structured = render_action(tables, action, action_length)
        written = render_command(tables, jnp.maximum(cmd, 0), action_length)
        names = jnp.where(ins >= 0, tables.name_length[jnp.maximum(ins, 0)] + 2, 0)
        craft_need = (
            3
            + tables.name_length[jnp.maximum(it, 0)]
            + jnp.sum(jnp.where(jnp.arange(ins.shape[0]) < n, names, 0))
        )
        need = jnp.select(
            [cmd >= 0, k == ActionKind.CRAFT, k == ActionKind.GET],
            [
                tables.command_length[jnp.maximum(cmd, 0)],
                craft_need,
                2 + tables.name_length[jnp.maximum(it, 0)],
            ],
            1,
        )
        return jnp.where(cmd >= 0, written, structured), need

    i32 = lambda x: jnp.asarray(x, jnp.int32)  # noqa: E731
    args = map(i32, (kind, item, count, inputs, input_counts, n_inputs, command))
    action_tokens, action_need = jax.vmap(jax.vmap(one_action))(*args)
    return state_tokens, action_tokens, state_need, jnp.max(action_need)


@functools.partial(jax.jit, static_argnames=("length", "n_items"))
def _render_subgoals(tables: Tables, items, counts, length: int, n_items: int):
    """Sparse subgoals [..., E] -> tokens [..., length], with the longest need."""
    dense = dense_subgoals(items, counts, n_items)
    lead = dense.shape[:-1]
    flat = dense.reshape(-1, n_items)
    tokens = jax.vmap(lambda c: render_counts(tables, c, length))(flat)
    return tokens.reshape(*lead, length), jnp.max(_counts_need(tables, flat), initial=0)


def _check_need(need, length: int, what: str):
    need = int(need)
    if need > length:
        if need >= 1 << 20:
            raise ValueError(f"a {what} holds a count above {MAX_NUMBER}, which has no token")
        raise ValueError(f"a {what} needs {need} tokens, more than {what}_length = {length}")


class _Batch:
    """Everything rendered for a batch of trajectories of one split."""

    def __init__(
        self,
        split: Split,
        decomposition: str,
        index,
        world,
        tokenizer,
        state_length,
        action_length,
        subgoal_length,
    ):
        if decomposition not in split.subgoals:
            raise ValueError(
                f"decomposition {decomposition!r} is not in this dataset; it has "
                f"{', '.join(split.subgoals)}"
            )
        tables = tokenizer.tables
        demos = split.demos
        self.index = np.asarray(index)
        self.demos = demos
        self.length = np.asarray(demos.length)[self.index].astype(np.int64)
        states = replay_states(world, demos, self.index)  # [B, T + 1, I]
        self.steps = states.shape[1] - 1
        cut = lambda x: np.asarray(x)[self.index, : self.steps]  # noqa: E731
        fields = (
            demos.kind,
            demos.item,
            demos.count,
            demos.inputs,
            demos.input_counts,
            demos.n_inputs,
            demos.command,
        )
        s_tok, a_tok, s_need, a_need = _render_steps(
            tables,
            states,
            *map(cut, fields),
            state_length=state_length,
            action_length=action_length,
        )
        _check_need(s_need, state_length, "state")
        _check_need(a_need, action_length, "action")
        self.states = states
        self.state_tokens, self.action_tokens = np.asarray(s_tok), np.asarray(a_tok)
        subgoals = split.subgoals[decomposition]
        items, counts, boundaries, exists = subgoals.padded(self.index)
        shown = shown_items(decomposition, items, world.n_items)
        g_tok, g_need = _render_subgoals(
            tables, shown, counts, length=subgoal_length, n_items=world.n_items
        )
        _check_need(g_need, subgoal_length, "subgoal")
        self.subgoal_tokens = np.asarray(g_tok)  # [B, K, Lg]
        self.items, self.counts = items.astype(np.int32), counts.astype(np.int32)
        self.boundaries = boundaries.astype(np.int64)
        self.reached = exists & (self.boundaries >= 0)
        self.goal = np.asarray(world.goals)[np.asarray(demos.goal_index)[self.index].astype(int)]
        self.commands = np.asarray(demos.commands)[self.index].astype(np.int32)

    def state_pair(self, b, t, state_form):
        """States s_{t-1} (empty at t = 0) and s_t for rows (b, t)."""
        if state_form == "counts":
            states = np.asarray(self.states)
            prev = np.where((t > 0)[:, None], states[b, np.maximum(t - 1, 0)], 0)
            return prev.astype(np.int16), states[b, t].astype(np.int16)
        prev = np.where((t > 0)[:, None], self.state_tokens[b, np.maximum(t - 1, 0)], 0)
        return prev.astype(np.int32), self.state_tokens[b, t].astype(np.int32)


def _check_form(state_form: str):
    if state_form not in ("tokens", "counts"):
        raise ValueError(f"state_form must be 'tokens' or 'counts', got {state_form!r}")


def _batches(split: Split, index, batch: int):
    """Trajectory indices in batches of similar length (one scan bucket each)."""
    index = np.arange(split.n) if index is None else np.asarray(index)
    order = index[np.argsort(np.asarray(split.demos.length)[index], kind="stable")]
    return [order[i : i + batch] for i in range(0, order.size, batch)]


def _concat(parts: list[dict], order_keys: Sequence[str]) -> dict:
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    order = np.lexsort(tuple(out[k] for k in reversed(order_keys)))
    return {k: v[order] for k, v in out.items()}


def phi(
    split: Split,
    decomposition: str,
    index=None,
    valid_only: bool = False,
    state_form: str = "tokens",
    world=None,
    tokenizer=None,
    state_length: int = STATE_LENGTH,
    action_length: int = ACTION_LENGTH,
    subgoal_length: int = SUBGOAL_LENGTH,
    batch: int = 1024,
) -> dict[str, np.ndarray]:
    """Φ for the trajectories at `index` of `split` (all by default), rows ordered by
    (trajectory, t).  `state_form="counts"` gives int16 count vectors [N, n_items] instead
    of state tokens (for small batches)."""
    _check_form(state_form)
    world, tokenizer = _defaults(world, tokenizer)
    parts = []
    for chunk in _batches(split, index, batch):
        r = _Batch(
            split,
            decomposition,
            chunk,
            world,
            tokenizer,
            state_length,
            action_length,
            subgoal_length,
        )
        t_grid = np.arange(r.steps)[None, :]
        live = t_grid < r.length[:, None]  # [B, T]
        if valid_only:
            live &= np.asarray(r.demos.valid)[r.index, : r.steps]
        b, t = np.nonzero(live)
        # g̃ of step t: the first reached subgoal whose boundary lies after t.
        after = r.reached[b] & (r.boundaries[b] > t[:, None])
        if not after.any(1).all():
            raise AssertionError("a step after the last reached subgoal: the goal was not last")
        k = np.argmax(after, axis=1)
        prev, state = r.state_pair(b, t, state_form)
        demos = r.demos
        parts.append(
            {
                "state_prev": prev,
                "state": state,
                "action": r.action_tokens[b, t].astype(np.int32),
                "subgoal": r.subgoal_tokens[b, k].astype(np.int32),
                "subgoal_items": r.items[b, k],
                "subgoal_counts": r.counts[b, k],
                "subgoal_index": k.astype(np.int32),
                "commands": r.commands[b],
                "goal": r.goal[b].astype(np.int32),
                "valid": np.asarray(demos.valid)[r.index[b], t],
                "injected": np.asarray(demos.injected)[r.index[b], t],
                "trajectory": r.index[b].astype(np.int32),
                "t": t.astype(np.int32),
            }
        )
    return _concat(parts, ("trajectory", "t"))


def phi0(
    split: Split,
    decomposition: str,
    index=None,
    drop_empty: bool = False,
    state_form: str = "tokens",
    world=None,
    tokenizer=None,
    state_length: int = STATE_LENGTH,
    subgoal_length: int = SUBGOAL_LENGTH,
    goal_length: int = GOAL_LENGTH,
    batch: int = 1024,
) -> dict[str, np.ndarray]:
    """Φ0 for the trajectories at `index` of `split`: one row per reached subgoal, ordered
    by (trajectory, subgoal_index)."""
    _check_form(state_form)
    world, tokenizer = _defaults(world, tokenizer)
    parts = []
    for chunk in _batches(split, index, batch):
        r = _Batch(
            split,
            decomposition,
            chunk,
            world,
            tokenizer,
            state_length,
            ACTION_LENGTH,
            subgoal_length,
        )
        # Start of subgoal k's subtrajectory: the previous reached boundary (0 for the first).
        reached_b = np.where(r.reached, r.boundaries, 0)
        previous = np.maximum.accumulate(reached_b, axis=1)
        start = np.concatenate([np.zeros((len(chunk), 1), np.int64), previous[:, :-1]], 1)
        keep = r.reached & ~(drop_empty & (start == r.boundaries))
        b, k = np.nonzero(keep)
        i = start[b, k]
        prev, state = r.state_pair(b, i, state_form)
        last_k = r.reached.shape[1] - 1 - np.argmax(r.reached[:, ::-1], axis=1)
        goal_tokens = np.asarray(
            jax.vmap(lambda g: render_goal(tokenizer.tables, g, goal_length))(jnp.asarray(r.goal))
        )
        parts.append(
            {
                "state_prev": prev,
                "state": state,
                "subgoal": r.subgoal_tokens[b, k].astype(np.int32),
                "subgoal_items": r.items[b, k],
                "subgoal_counts": r.counts[b, k],
                "subgoal_index": k.astype(np.int32),
                "goal": r.goal[b].astype(np.int32),
                "goal_tokens": goal_tokens[b].astype(np.int32),
                "commands": r.commands[b],
                "start": i.astype(np.int32),
                "end": r.boundaries[b, k].astype(np.int32),
                "last": k == last_k[b],
                "trajectory": r.index[b].astype(np.int32),
            }
        )
    return _concat(parts, ("trajectory", "subgoal_index"))


def iter_batches(
    build,
    split: Split,
    decomposition: str,
    trajectories: int = 4096,
    key: jax.Array | None = None,
    **options,
) -> Iterator[dict]:
    """`build` (`phi` or `phi0`) over successive groups of `trajectories` trajectories
    (shuffled by `key` if given), so that a large split never sits in memory rendered."""
    index = np.arange(split.n)
    if key is not None:
        index = np.asarray(jax.random.permutation(key, split.n))
    for start in range(0, split.n, trajectories):
        yield build(split, decomposition, index=index[start : start + trajectories], **options)


def text_corpus(
    split: Split,
    decompositions: Sequence[str] | None = None,
    length: int = STATE_LENGTH,
    heldout_share: float = 0.05,
    seed: int = 0,
    world=None,
    tokenizer=None,
    index=None,
    batch: int = 1024,
) -> dict[str, np.ndarray]:
    """The distinct texts of `CORPUS_KINDS`, `tokens [N, length]` int32 (PAD padded), each
    row's `kind` (index into CORPUS_KINDS of its first occurrence in that order) and
    `heldout` (a random `heldout_share` of the distinct rows, drawn from `seed`)."""
    if not 0.0 <= heldout_share < 1.0:
        raise ValueError(f"heldout_share must lie in [0, 1), got {heldout_share}")
    world, tokenizer = _defaults(world, tokenizer)
    tables = tokenizer.tables
    names = list(split.subgoals) if decompositions is None else list(decompositions)
    rows, kinds = [], []

    def add(tokens, kind):
        tokens = np.asarray(tokens, np.int32).reshape(-1, tokens.shape[-1])
        tokens = tokens[tokens.any(1)]  # the empty inventory is no text
        pad = np.zeros((tokens.shape[0], length), np.int32)
        pad[:, : min(length, tokens.shape[1])] = tokens[:, :length]
        rows.append(np.unique(pad, axis=0))
        kinds.append(np.full(rows[-1].shape[0], CORPUS_KINDS.index(kind), np.int8))

    for chunk in _batches(split, index, batch):
        r = _Batch(
            split, names[0], chunk, world, tokenizer, length, min(length, ACTION_LENGTH), length
        )
        live = np.arange(r.steps + 1)[None, :] <= r.length[:, None]
        add(r.state_tokens[live], "inventory")
        add(r.action_tokens[live[:, 1:]], "action")
        for name in names:
            items, counts, _, exists = split.subgoals[name].padded(chunk)
            shown = shown_items(name, items, world.n_items)
            tokens, need = _render_subgoals(
                tables, shown, counts, length=length, n_items=world.n_items
            )
            _check_need(need, length, "subgoal")
            add(np.asarray(tokens)[exists], "subgoal")
    goals = jnp.asarray(world.goals)
    add(jax.vmap(lambda g: render_goal(tables, g, length))(goals), "goal")
    commands = jnp.arange(tables.command_tokens.shape[0])
    add(jax.vmap(lambda c: render_command(tables, c, length))(commands), "command")
    closed = {row.tobytes() for row in np.concatenate(rows[-2:])}
    # Distinct rows; kinds are sorted so that the first occurrence is the lowest kind.
    tokens, kind = np.concatenate(rows), np.concatenate(kinds)
    order = np.argsort(kind, kind="stable")
    tokens, first = np.unique(tokens[order], axis=0, return_index=True)
    kind = kind[order][first]
    # The goals and commands are closed sets the agents read and write exactly: they are
    # always trained on; the held-out share is drawn from the other (open-ended) texts.
    open_rows = np.nonzero([row.tobytes() not in closed for row in tokens])[0]
    n_heldout = min(int(round(heldout_share * tokens.shape[0])), open_rows.size)
    heldout = np.zeros(tokens.shape[0], bool)
    pick = np.asarray(jax.random.permutation(jax.random.key(seed), open_rows.size))[:n_heldout]
    heldout[open_rows[pick]] = True
    return {"tokens": tokens, "kind": kind, "heldout": heldout}
