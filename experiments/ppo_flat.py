"""Flat PPO on TextCraft: rejax's PPO on the gymnax env, the baseline a JAX RL user tries
first, with and without the action mask.

    python experiments/ppo_flat.py --preset cpu        # <= 30 min on 2 CPU cores
    python experiments/ppo_flat.py --preset quick      # the same training, quick splits

Each variant is one program: `jax.vmap(PPO.train)` over three seeds. Training draws
tasks from the reference's `reset(seed=s)` tasks for seeds 10_000.. (the goals in turn,
`seed % 397`: each as often as any other, or once more). Evaluation: the policy greedy
(argmax of the, possibly masked, logits) and sampled, for the same step budget as Table
1's planner and random rows (subgoal budget x employee steps = 80 env steps), on the
test split and on ADaPT's 200 games; success, mean env steps and invalid-action rate as
in Table 1, success split by the planner's plan length, and two floors over the same
discrete actions (a uniform choice among all K, and among the mask's allowed ones).

Seed k's agent is scored on seed k's test split: the pipeline run's of the same preset
(`<root>/<preset>/seed<k>/llm/data`, the games Table 1's seed-k rows are scored on) when
that dataset exists, as many games as that preset's evaluation plays (`--test-games`
overrides); otherwise as many reference tasks for seeds 1_000_000..
(sampled the way the pipeline's generator samples its task instances). The JSON's
`test_source` says, per seed, which it was; Table 1 takes a seed's test cell only from
its own split.

The `quick` preset trains PPO exactly as `cpu` does (the whole script took 5 to 11 min
here for both variants and three seeds, which a quick session affords; a shorter training
would only weaken the row) and differs in where it is scored: the quick pipeline's test splits, so
that Table 1 at the quick preset has the flat PPO rows beside its own.

The mask: rejax's PPO has no action-mask input, so the masked variant uses the env's
`mask_in_obs` (the mask is the observation's tail) and a `DiscretePolicy` subclass that
sets masked logits to -1e9, handed to PPO through a `create_agent` override, with a
`normalize_obs` override that leaves the mask tail 0 / 1 (about 20 lines, `masked_ppo`;
the unmasked variant is `PPO.create(env=..., env_params=...)` alone).

Output: experiments/results/ppo_flat_<preset>.{json,md} and ppo_flat_<preset>.png (the
learning curve: rejax's periodic evaluation, mean return = success rate of sampled
actions on 128 training-pool episodes).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import common  # noqa: E402

# rejax's running observation normalisation is on: the observation holds raw counts and
# item / command ids (up to ~700), and on them rejax's initial MLP policy is all but
# deterministic (entropy ~0 on most starts), which measured 0.02-0.09 sampled success
# on training tasks where a uniform choice over the same allowed actions gets most games.
NORMALIZE = dict(normalize_observations=True)
PRESETS = {  # total_timesteps per seed and the PPO settings that differ from rejax's
    "smoke": dict(
        **NORMALIZE,
        total_timesteps=8192,
        num_envs=16,
        num_steps=64,
        eval_freq=4096,
        num_epochs=2,
        num_minibatches=4,
    ),
    "cpu": dict(
        **NORMALIZE,
        total_timesteps=524_288,
        num_envs=64,
        num_steps=64,
        eval_freq=65_536,
        num_epochs=4,
        num_minibatches=8,
    ),
}
PRESETS["quick"] = dict(PRESETS["cpu"])  # same training; scored on the quick splits
SEEDS = (0, 1, 2)
BUDGET = 80  # Table 1's step budget: subgoal_budget (10) x rollout_steps (8)
PLAN_BINS = ((1, 4), (5, 8), (9, 16), (17, BUDGET))  # planner steps, inclusive
VARIANTS = ("plain", "masked")


def masked_ppo():
    """rejax's PPO whose policy cannot pick an action the observation's tail masks."""
    import distrax
    import jax.numpy as jnp
    from rejax import PPO
    from rejax.networks import DiscretePolicy

    class MaskedPolicy(DiscretePolicy):
        def _action_dist(self, obs):
            logits = self.action_logits(self.features(obs))
            mask = obs[..., -self.action_dim :] > 0.5
            return distrax.Categorical(logits=jnp.where(mask, logits, -1e9))

    class MaskedPPO(PPO):
        @classmethod
        def create_agent(cls, config, env, env_params):
            agent = super().create_agent(config, env, env_params)
            a = agent["actor"]
            agent["actor"] = MaskedPolicy(a.action_dim, a.hidden_layer_sizes, a.activation)
            return agent

        def normalize_obs(self, rms_state, x):  # the mask tail stays 0 / 1
            k = self.env.action_space(self.env_params).n
            return super().normalize_obs(rms_state, x).at[..., -k:].set(x[..., -k:])

    return MaskedPPO


def policy_rollouts(env, choose, pool, budget: int, key):
    """Episodes of one policy on every task of `pool`: (solved, steps, invalid).

    `choose(key, obs, state) -> action`; game i draws its keys from `fold_in(key, i)`."""
    import jax
    import jax.numpy as jnp

    from scope_jax.env import core
    from scope_jax.gymnax import EnvState

    def episode(game_key, task, get_item, get_count):
        state = EnvState(core.reset(env.world, task), get_item, get_count, jnp.int32(0))

        def body(carry, step_key):
            state, steps, invalid = carry
            live = ~state.core.done
            action = choose(step_key, env.get_obs(state), state)
            new, result = core.step(env.world, state.core, env.decode(state, action))
            state = state.replace(
                core=jax.tree.map(lambda a, b: jnp.where(live, a, b), new, state.core)
            )
            return (state, steps + live, invalid + (live & ~result.valid)), None

        (state, steps, invalid), _ = jax.lax.scan(
            body, (state, jnp.int32(0), jnp.int32(0)), jax.random.split(game_key, budget)
        )
        return state.core.done, steps, invalid

    n = pool.get_item.shape[0]
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(n))
    return jax.vmap(episode)(keys, pool.task, pool.get_item, pool.get_count)


def ppo_chooser(algo, trained, sample: bool):
    """The trained policy's action: the argmax of its (possibly masked) logits, or a
    sample from them. `trained`: (actor params, observation statistics), the observation
    normalised as in training."""
    import jax

    actor_params, obs_rms_state = trained

    def choose(key, obs, state):
        if algo.normalize_observations:
            obs = algo.normalize_obs(obs_rms_state, obs)
        dist = algo.actor.apply(actor_params, obs[None], method=lambda m, o: m._action_dist(o))
        logits = dist.logits[0]
        return jax.random.categorical(key, logits) if sample else logits.argmax()

    return choose


def random_chooser(env, masked: bool):
    """The floor at the same budget over the same `Discrete(K)` actions: uniform over all
    K, or over those the action mask allows (the mask's actions all succeed, so this agent
    never makes an invalid move)."""
    import jax
    import jax.numpy as jnp

    def choose(key, obs, state):
        allowed = env.action_mask(state) if masked else jnp.ones(env.num_actions, bool)
        return jax.random.categorical(key, jnp.where(allowed, 0.0, -jnp.inf))

    return choose


def summary(solved, steps, invalid, plan_length) -> dict:
    solved, steps, invalid = (np.asarray(x) for x in (solved, steps, invalid))
    split = {}
    for lo, hi in PLAN_BINS:
        keep = (plan_length >= lo) & (plan_length <= hi)
        split[f"{lo}-{hi}"] = {
            "games": int(keep.sum()),
            "success": float(solved[keep].mean()) if keep.any() else None,
        }
    return {
        "games": int(solved.size),
        "success": float(solved.mean()),
        # Per game, in the set's order, as `pipeline.starts.solved_string` writes them: Table
        # 1 pairs these with its other rows' outcomes on the same games.
        "solved": "".join("1" if s else "0" for s in solved.reshape(-1)),
        "mean_env_steps": float(steps.mean()),
        "invalid_action_rate": float(invalid.sum() / max(steps.sum(), 1)),
        "by_plan_length": split,
    }


def held_out_source(root: str, seed: int, preset: str = "cpu") -> dict:
    """Where seed `seed`'s test games come from: `{"kind": "pipeline", "seed", "data",
    "preset"}` (that seed's pipeline dataset of `preset`) or `{"kind": "reference", ...}` (no
    such dataset: reference tasks)."""
    data = os.path.abspath(
        os.path.join(common.run_folder(root, preset, seed, common.BASE_VARIANT), "data")
    )
    found = os.path.exists(os.path.join(data, "manifest.json"))
    return {"kind": "pipeline" if found else "reference", "seed": seed, "data": data,
            "preset": preset}  # fmt: skip


def source_text(source) -> str:
    """One line for the markdown: per seed, or the single string older files hold."""
    if isinstance(source, str):
        return source
    parts = []
    for seed, s in sorted(source.items(), key=lambda kv: int(kv[0])):
        if s["kind"] == "pipeline":
            what = f"its {s.get('preset', 'cpu')} pipeline test split ({s['data']})"
        else:
            what = f"reference tasks for seeds 1000000.. (no dataset at {s['data']})"
        parts.append(f"seed {seed}: {what}")
    return "; ".join(parts)


def eval_sets(env, root: str, test_games: int, preset: str = "cpu"):
    """({seed: {name: (pool, planner plan lengths)}}, {seed: test source}, {seed: {name:
    [game identity]}}): each seed's own test split (see `held_out_source`) and ADaPT's 200
    games (the same for every seed). A game's identity is what the pipeline's per-game
    files record of it (the goal's item name on the test split, the file line on ADaPT's),
    so that Table 1 checks it pairs outcomes on the same games."""
    import jax

    from scope_jax.evaluation.games import adapt_path, load_games
    from scope_jax.gymnax import pool_from_tasks, reference_tasks
    from scope_jax.planning.planner import rollout_plan
    from scope_jax.world.compiled import default_book

    world, book = env.world, default_book()
    plans = jax.jit(jax.vmap(lambda t: rollout_plan(world, t, BUDGET).length))

    def prepared(tasks):
        return pool_from_tasks(env, tasks), np.asarray(plans(tasks))

    adapt = adapt_path("default")
    shared, shared_identity = {}, {}
    if adapt:
        tasks, meta, _ = load_games(adapt, book, world)
        shared["adapt"] = prepared(tasks)
        shared_identity["adapt"] = [{"line": m["line"]} for m in meta]
    sets, sources, identity = {}, {}, {}
    for seed in SEEDS:
        source = held_out_source(root, seed, preset)
        if source["kind"] == "pipeline":
            from scope_jax.data.storage import load_dataset
            from scope_jax.pipeline.evaluation import test_games as evaluation_test_games

            # The evaluation stage's games of that seed's run.
            dataset = load_dataset(source["data"])
            test = evaluation_test_games(dataset, world, seed, test_games)
        else:
            test = reference_tasks(world, np.arange(1_000_000, 1_000_000 + test_games))
        sets[seed] = {"test": prepared(test)} | shared
        sources[str(seed)] = source
        identity[str(seed)] = {
            "test": [{"goal": book.items[int(g)]} for g in np.asarray(test.goal)]
        } | shared_identity
    return sets, sources, identity


def evaluate(run, policy_params, sets) -> dict:
    """{seed: {set: summary}}: `run(policy_params, pool, keys [S])`, game keys from each
    seed's key; seed k's row from its own sets (`sets[k]`: see `eval_sets`), so a pool that
    every seed shares (ADaPT's) runs once."""
    import jax

    keys = jax.vmap(lambda seed: jax.random.fold_in(jax.random.key(seed), 1))(np.asarray(SEEDS))
    rows = {str(seed): {} for seed in SEEDS}
    done = {}  # id(pool) -> outputs: one run per distinct pool
    for s, seed in enumerate(SEEDS):
        for name, (pool, lengths) in sets[seed].items():
            if id(pool) not in done:
                done[id(pool)] = [np.asarray(x) for x in run(policy_params, pool, keys)]
            rows[str(seed)][name] = summary(*(x[s] for x in done[id(pool)]), lengths)
    return rows


def git_state() -> dict:
    def run(*args):
        return subprocess.run(
            ["git", *args], capture_output=True, text=True, cwd=common.HERE
        ).stdout.strip()

    return {"commit": run("rev-parse", "HEAD"), "dirty": bool(run("status", "--porcelain"))}


def train_variant(variant: str, settings: dict, params):
    """rejax's PPO on one variant, `jax.vmap`ped over SEEDS in one compiled program."""
    import jax
    from rejax import PPO

    from scope_jax.gymnax import TextCraft

    env = TextCraft(mask_in_obs=variant == "masked")
    algo = (masked_ppo() if variant == "masked" else PPO).create(
        env=env, env_params=params, **settings
    )
    keys = jax.vmap(jax.random.key)(np.asarray(SEEDS))
    began = time.perf_counter()
    train = jax.jit(jax.vmap(algo.train)).lower(keys).compile()
    compile_s = time.perf_counter() - began
    began = time.perf_counter()
    ts, (lengths, returns) = jax.block_until_ready(train(keys))
    train_s = time.perf_counter() - began
    steps = len(SEEDS) * settings["total_timesteps"]
    curve = {
        "env_steps": [i * settings["eval_freq"] for i in range(returns.shape[1])],
        "mean_return": np.asarray(returns.mean(-1)).tolist(),
        "mean_length": np.asarray(lengths.mean(-1)).tolist(),
    }
    timing = {
        "compile_s": compile_s,
        "train_s": train_s,
        "env_steps": steps,
        "env_steps_per_s": steps / train_s,
    }
    return env, algo, ts, curve, timing


def plot(curves: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for variant, curve in curves.items():
        x = np.asarray(curve["env_steps"])
        y = np.asarray(curve["mean_return"])  # [seeds, evals]
        for row in y:
            ax.plot(x, row, color="C0" if variant == "plain" else "C1", alpha=0.35, lw=1)
        ax.plot(
            x,
            y.mean(0),
            color="C0" if variant == "plain" else "C1",
            lw=2,
            label=f"PPO, {'with' if variant == 'masked' else 'without'} action mask",
        )
    ax.set_xlabel("env steps per seed")
    ax.set_ylabel("success (training tasks, sampled actions)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def table_rows(data: dict) -> list[tuple[str, str, dict, str]]:
    """(label, short name, {seed: {set: summary}}, training env steps/s) of every row."""
    rows = []
    for variant in VARIANTS:
        row = data["variants"][variant]
        mask = "with" if variant == "masked" else "without"
        speed = f"{row['timing']['env_steps_per_s']:,.0f}"
        rows.append((f"PPO {mask} action mask, greedy", variant, row["per_seed"], speed))
        if "per_seed_sampled" in row:  # files made before the sampled evaluation have none
            rows.append((f"PPO {mask} action mask, sampled", f"{variant}, sampled",
                         row["per_seed_sampled"], speed))  # fmt: skip
    labels = {"random": "random action (uniform over the K actions)",
              "random-masked": "random allowed action (uniform over the mask)"}  # fmt: skip
    for name, row in data.get("floors", {}).items():
        rows.append((labels.get(name, name), name, row["per_seed"], "-"))
    return rows


def markdown(data: dict, meta: dict) -> str:
    lines = [
        f"# Flat PPO (rejax) on TextCraft, `{data['preset']}` preset, seeds "
        f"{', '.join(map(str, SEEDS))}",
        "",
        "| setting | test split | ADaPT 200 | env steps/s (training) |",
        "|---|---|---|---|",
    ]
    rows = table_rows(data)
    for label, _, per_seed, speed in rows:
        cells = []
        for name in ("test", "adapt"):
            values = [s[name]["success"] for s in per_seed.values() if name in s]
            cells.append(common.spread_text(common.spread(values)) if values else "-")
        lines.append(f"| {label} | {cells[0]} | {cells[1]} | {speed} |")
    lines += [
        "",
        "Success by the planner's plan length (mean over seeds; games in the bin, all seeds):",
        "",
        "| setting | set | " + " | ".join(f"{lo}-{hi} steps" for lo, hi in PLAN_BINS) + " |",
        "|---|---|" + "---|" * len(PLAN_BINS),
    ]
    for _, short, per_seed, _ in rows:
        for name in ("test", "adapt"):
            seeds = [s[name] for s in per_seed.values() if name in s]
            if not seeds:
                continue
            cells = []
            for lo, hi in PLAN_BINS:
                b = f"{lo}-{hi}"
                # Each seed's own split: its bins hold different games (all seeds' count).
                bins = [s["by_plan_length"][b] for s in seeds]
                games = sum(x["games"] for x in bins)
                vals = [x["success"] for x in bins if x["games"]]
                cells.append("-" if games == 0 else f"{np.mean(vals):.3f} ({games})")
            lines.append(f"| {short} | {name} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Greedy: the argmax of the policy's (masked) logits; sampled: actions drawn from "
        "them; the random rows are the floor at the same budget over the same actions "
        f"(per seed, game keys from the seed). Test split: {source_text(data['test_source'])}. "
        f"Settings: {data['settings']}; step budget {BUDGET}; training tasks: reference "
        f"seeds {data['train_seeds']}.",
        f"Git {data['git']['commit'][:10]} ({'dirty' if data['git']['dirty'] else 'clean'}), "
        f"{data['date']}.",
        "",
        common.provenance_line(meta),
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="cpu", choices=tuple(PRESETS))
    parser.add_argument("--root", default=common.DEFAULT_ROOT, help="where pipeline runs live")
    parser.add_argument("--test-games", type=int, default=None,
                        help="test games per seed (default: the pipeline preset's own "
                             "evaluation count, the games Table 1 scores on)")  # fmt: skip
    parser.add_argument("--train-tasks", type=int, default=4096)
    parser.add_argument("--results", default=common.RESULTS)
    args = parser.parse_args(argv)
    began, started = time.perf_counter(), common.now()
    import jax

    from scope_jax.gymnax import TextCraft, make_params

    settings = PRESETS[args.preset]
    if args.test_games is None:
        from scope_jax.presets import get_preset

        args.test_games = get_preset(args.preset).budget.evaluation.test_games
    if args.test_games < 1:
        parser.error("--test-games must be >= 1")
    first_seed = 10_000
    # The task pool (and its get actions) does not depend on the variant: built once.
    params = make_params(
        TextCraft(), n_tasks=args.train_tasks, first_seed=first_seed, max_steps=BUDGET
    )
    variants, curves, sets, source, identity = {}, {}, None, "", {}
    for variant in VARIANTS:
        env, algo, ts, curve, timing = train_variant(variant, settings, params)
        if sets is None:
            sets, source, identity = eval_sets(env, args.root, args.test_games, args.preset)
        # The pools are arguments, not constants: XLA would constant-fold them.
        params_all = (ts.actor_ts.params, ts.obs_rms_state)
        per_seed, per_seed_sampled = {}, {}
        for sample, out_rows in ((False, per_seed), (True, per_seed_sampled)):
            run = jax.jit(
                jax.vmap(
                    lambda p, pool, key, sample=sample, env=env, algo=algo: policy_rollouts(
                        env, ppo_chooser(algo, p, sample), pool, BUDGET, key
                    ),
                    in_axes=(0, None, 0),
                )
            )
            out_rows |= evaluate(run, params_all, sets)
        variants[variant] = {
            "per_seed": per_seed,
            "per_seed_sampled": per_seed_sampled,
            "timing": timing,
        }
        curves[variant] = curve
        print(
            f"{variant}: {timing['env_steps_per_s']:,.0f} env steps/s, "
            f"{timing['train_s']:.0f} s training",
            file=sys.stderr,
        )
    # The floor at the same budget over the same discrete actions, per seed.
    floors = {}
    env = TextCraft()  # the plain env: the floors read the mask from the state, not the obs
    for name, masked in (("random", False), ("random-masked", True)):
        run = jax.jit(
            jax.vmap(
                lambda p, pool, key, masked=masked, env=env: policy_rollouts(
                    env, random_chooser(env, masked), pool, BUDGET, key
                ),
                in_axes=(None, None, 0),
            )
        )
        floors[name] = {"per_seed": evaluate(run, None, sets)}
    meta = common.provenance(argv, started, began)
    data = {
        "preset": args.preset,
        "seeds": list(SEEDS),
        "settings": settings,
        "budget": BUDGET,
        "train_seeds": f"{first_seed}..{first_seed + args.train_tasks - 1}",
        "test_source": source,
        "game_identity": identity,
        "variants": variants,
        "floors": floors,
        "curves": curves,
        "git": git_state(),
        "date": started,
        **meta,
    }
    os.makedirs(args.results, exist_ok=True)
    plot(curves, os.path.join(args.results, f"ppo_flat_{args.preset}.png"))
    common.write_results(f"ppo_flat_{args.preset}", data, markdown(data, meta), args.results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
