"""The pretrained agents shipped in results/: one way to load one, and their index.

    import agent_mpo
    actor = agent_mpo.pretrained()                    # the best agent, sampling its actions
    actor = agent_mpo.pretrained("ladder/b", deterministic=True)
    agent_mpo.pretrained_names()                      # every shipped agent, "best" first

Each shipped agent is a run folder under results/ holding its export (agent.safetensors:
agent_mpo.export, the online parameters, duals and step counts), its model card
(AGENT.md), its training log and figures and its held-out CT files; full training states
live in ignored run folders (runs/). results/agents.json is the hand-written catalogue
(each agent's name, folder, one line on what it is, the commands that trained it, the
limits known); results/index.json adds what the folders measure (steps, hours, CT with
sampled and mean actions over every held-out world recorded for the exported parameters,
Delta_mem where eval memory wrote memory/memory.json, the parents a warm start came from,
what was privileged in training) and names the best: the highest held-out CT with
sampled actions, the mode of the README's headline figures. results/README.md and every
AGENT.md are made from index.json:

    python -m agent_mpo.shipped --build     # rewrites index.json, README.md, AGENT.md
    python -m agent_mpo.shipped --check     # exits 1 naming a file out of date
    python -m agent_mpo.shipped             # lists the agents

Acting modes: `pretrained()` samples its actions (deterministic=False, seeded by `seed`),
as training does and as every CT figure in the README was measured (agent_mpo.held_out_ct's
"sampled_actions"); deterministic=True acts with the policy's mean, the default of
agent_mpo.load_actor, of python -m eval and of the human studies.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys
from typing import Any

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "results")
CATALOGUE = "agents.json"
INDEX = "index.json"
README = "README.md"
CARD = "AGENT.md"
BEST = "best"
MODES = ("sampled_actions", "mean_action")
DTYPE_NOTE = ("float32: stored as float16 (half the bytes), the best agent's recorded world "
              "900000000 measured CT 0.583 instead of 0.486 with sampled actions (solo score "
              "4 instead of 7, half 17 instead of 16), so the exports keep float32")


def _results(results: str | None) -> str:
    return os.fspath(results) if results is not None else RESULTS


def _read_json(path: str):
    with open(path) as f:
        return json.load(f)


def load_index(results: str | None = None) -> dict[str, Any]:
    """results/index.json: {"best": name, "agents": [entry, ...], ...}."""
    path = os.path.join(_results(results), INDEX)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no index of pretrained agents (a clone of the "
                                "repository has it; python -m agent_mpo.shipped --build "
                                "writes it)")
    return _read_json(path)


def pretrained_names(results: str | None = None) -> list[str]:
    """The names pretrained() takes: "best", then every shipped agent's."""
    return [BEST] + [entry["name"] for entry in load_index(results)["agents"]]


def entry(name: str = BEST, results: str | None = None) -> dict[str, Any]:
    """The index entry of the shipped agent `name` ("best": the index's best)."""
    index = load_index(results)
    wanted = index["best"] if name == BEST else name
    for item in index["agents"]:
        if item["name"] == wanted:
            return item
    raise ValueError(f"name={name!r} is not a shipped agent; allowed: "
                     f"{pretrained_names(results)}")


def pretrained_path(name: str = BEST, results: str | None = None) -> str:
    """The export file of the shipped agent `name`."""
    item = entry(name, results)
    return os.path.join(_results(results), item["path"], item["file"])


def pretrained(name: str = BEST, deterministic: bool = False, seed: int = 0,
               results: str | None = None):
    """The actor of the shipped agent `name` (pretrained_names(); default the best),
    sampling its actions with generator seed `seed` (as its README figures were
    measured), or acting with the policy's mean if `deterministic`."""
    from agent_mpo import load_actor
    return load_actor(pretrained_path(name, results), deterministic=deterministic, seed=seed)


# ------------------------------------------------------------------ what a folder measures
def _own_setting_files(folder: str) -> list[str]:
    return sorted(glob.glob(os.path.join(folder, "ct*.json"))
                  + glob.glob(os.path.join(folder, "held_out", "*.json")))


def held_out_worlds(folder: str, env_steps: int) -> dict[str, dict[int, dict]]:
    """{mode: {world seed: per-seed result}} over every own-setting held-out CT file in
    `folder` (ct*.json, held_out/*.json, as agent_mpo.held_out_ct writes them) that
    measured the parameters at `env_steps`; a world measured twice must agree."""
    worlds: dict[str, dict[int, dict]] = {mode: {} for mode in MODES}
    for path in _own_setting_files(folder):
        result = _read_json(path)
        if (not isinstance(result, dict) or not result.get("own_setting")
                or result.get("env_steps") != env_steps):
            continue
        for mode in MODES:
            for seed_result in result[mode]["per_seed"]:
                seed = int(seed_result["seed"])
                known = worlds[mode].setdefault(seed, seed_result)
                if known["ct"] != seed_result["ct"]:
                    raise ValueError(f"{path}: world {seed} ({mode}) has CT "
                                     f"{seed_result['ct']}, another file {known['ct']}")
    return worlds


def ct_summary(worlds: dict[int, dict]) -> dict[str, Any] | None:
    """CT over the worlds (mean and std over worlds, as CTResult's), with its parts."""
    if not worlds:
        return None
    rows = [worlds[seed] for seed in sorted(worlds)]
    mean = lambda key: float(np.mean([r[key] for r in rows]))
    return {"ct": mean("ct"), "ct_std": float(np.std([r["ct"] for r in rows])),
            "worlds": len(rows), "expert": mean("expert"), "full": mean("full"),
            "solo": mean("solo"), "half": mean("half")}


def read_log(folder: str) -> list[dict]:
    path = os.path.join(folder, "log.jsonl")
    if not os.path.isfile(path):
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def training_hours(rows: list[dict], upto: int | None = None) -> float:
    """Hours of training behind the log rows up to `upto` environment steps: a log row's
    wall_seconds counts the run's training time across resumes, a warm start's source
    run's included (run.py carries it on), so this is the largest one there."""
    seconds = [float(r.get("wall_seconds", 0.0)) for r in rows
               if upto is None or r["env_steps"] <= upto]
    return max(seconds, default=0.0) / 3600.0


def probabilistic_ct(folder: str, env_steps: int) -> dict[str, Any] | None:
    """CT in the paper's probabilistic setting per acting mode (held_out_ct --dropout
    probabilistic: ct_probabilistic.json in the run folder), with the flip probability;
    None when none measured the parameters at `env_steps` in the run's own task (a
    transfer test is not the run's figure)."""
    path = os.path.join(folder, "ct_probabilistic.json")
    if not os.path.isfile(path):
        return None
    result = _read_json(path)
    if (result.get("dropout") != "probabilistic" or result.get("env_steps") != env_steps
            or result.get("transfer") is not False):
        return None
    out = {"file": "ct_probabilistic.json",
           "dropout_probability": result["dropout_probability"]}
    for mode in MODES:
        out[mode] = ct_summary({int(r["seed"]): r for r in result[mode]["per_seed"]})
    return out


def memory_summary(folder: str) -> dict[str, Any] | None:
    """Delta_mem (mean, paired SE, worlds) per acting mode from eval memory's
    memory/memory.json in the run folder; None when there is none."""
    path = os.path.join(folder, "memory", "memory.json")
    if not os.path.isfile(path):
        return None
    numbers = _read_json(path)
    out = {"file": "memory/memory.json"}
    for label, measurement in numbers.get("measurements", {}).items():
        mode = measurement.get("mode")
        if mode in ("sampled", "mean") and measurement["policy"]["kind"] == "checkpoint":
            delta = measurement["summary"]["delta_mem"]
            out["sampled_actions" if mode == "sampled" else "mean_action"] = {
                "delta_mem": delta["mean"], "se": delta["se"],
                "worlds": measurement["summary"]["n"]}
    return out


def privileged(config) -> list[str]:
    """What the run read in training that its network never takes as an input (the
    network reads only the LIDAR and the previous reward)."""
    out = []
    if config.attention:
        out.append("the AVATAR reading (the co-player's position relative to the agent) as "
                   "the attention loss's target, masked where none is visible")
    if config.next_goal_weight > 0:
        out.append(f"the goal that pays next (wrappers.GoalSensor) as the next-goal head's "
                   f"target, its {config.next_goal_target} (next_goal_weight "
                   f"{config.next_goal_weight:g})")
    if config.recent_goals_weight > 0:
        out.append(f"the colours of its own last 3 goal entries (wrappers.GoalSensor, read "
                   f"from the game's state; the agent saw them) as the recent-goals head's "
                   f"target (recent_goals_weight {config.recent_goals_weight:g})")
    if config.shaping_scale > 0:
        out.append(f"potential-based shaping towards the goal that pays next once the expert "
                   f"is gone, in the stored return only (shaping_scale {config.shaping_scale:g})")
    return out


def _parent(folder: str, results: str) -> dict[str, Any] | None:
    path = os.path.join(folder, "warm_start.json")
    if not os.path.isfile(path):
        return None
    record = _read_json(path)
    source = record["checkpoint"]
    source_folder = os.path.normpath(os.path.join(folder, os.path.dirname(source)))
    return {"path": os.path.relpath(source_folder, results).replace(os.sep, "/"),
            "checkpoint": os.path.basename(source), "env_steps": int(record["env_steps"])}


def build_entry(item: dict[str, Any], results: str | None = None) -> dict[str, Any]:
    """The index entry of catalogue item `item`, from its run folder."""
    from agent_mpo import export
    results = _results(results)
    folder = os.path.join(results, item["path"])
    file = os.path.join(folder, export.FILE)
    meta = export.read_metadata(file)
    config, counters = meta["config"], meta["counters"]
    env_steps = int(counters["env_steps"])
    parent = _parent(folder, results)
    start = parent["env_steps"] if parent else 0
    # The export's training time (run.py's wall_seconds counter: every session behind the
    # parameters, a warm start's source included), else its log's.
    total = (counters["wall_seconds"] / 3600.0 if "wall_seconds" in counters
             else training_hours(read_log(folder), env_steps))
    parent_hours = (training_hours(read_log(os.path.join(results, parent["path"])),
                                   parent["env_steps"]) if parent else 0.0)
    worlds = held_out_worlds(folder, env_steps)
    ct = {mode: ct_summary(worlds[mode]) for mode in MODES}
    names = {i["path"]: i["name"] for i in _read_json(os.path.join(results, CATALOGUE))}
    if parent is not None:
        parent["name"] = names.get(parent["path"])
    reproduce = item.get("reproduce")
    if reproduce is not None:  # one recorded world that the exported parameters reproduce
        seed = int(reproduce["seed"])
        recorded = _read_json(os.path.join(folder, reproduce["file"]))
        if recorded.get("env_steps") != env_steps:
            raise ValueError(f"{item['name']}: {reproduce['file']} measured "
                             f"{recorded.get('env_steps')} steps, the export {env_steps}")
        found = [r for r in recorded["sampled_actions"]["per_seed"] if r["seed"] == seed]
        if not found:
            raise ValueError(f"{item['name']}: world {seed} is not in {reproduce['file']}")
        reproduce = {"file": reproduce["file"], "seed": seed, "mode": "sampled_actions",
                     "actor_seed": 0, "task": recorded["task"],
                     "task_kwargs": recorded["task_kwargs"],
                     **{k: found[0][k] for k in ("expert", "full", "solo", "half", "ct")}}
    return {
        "name": item["name"], "path": item["path"], "file": export.FILE, "card": CARD,
        "summary": item["summary"],
        "task": config.task, "task_overrides": [list(kv) for kv in config.task_overrides],
        "ablation": config.ablation, "preset": config.preset,
        "env_steps": env_steps, "stage_env_steps": env_steps - start,
        "hours": round(total - parent_hours, 2), "total_hours": round(total, 2),
        "parent": parent, "source_checkpoint": meta["source"], "dtype": meta["dtype"],
        "ct": ct, "ct_probabilistic": probabilistic_ct(folder, env_steps),
        "delta_mem": memory_summary(folder),
        "privileged": privileged(config), "command": item["command"],
        "limits": item["limits"], "reproduce": reproduce,
    }


def build_index(results: str | None = None) -> dict[str, Any]:
    """index.json's content from the catalogue and the run folders."""
    results = _results(results)
    agents = [build_entry(item, results) for item in _read_json(os.path.join(results,
                                                                             CATALOGUE))]
    scored = [a for a in agents if a["ct"]["sampled_actions"] is not None]
    best = max(scored, key=lambda a: a["ct"]["sampled_actions"]["ct"])["name"]
    return {"best": best,
            "best_by": "the highest held-out CT with sampled actions (the headline mode)",
            "acting_modes": {"sampled_actions": "actions sampled from the policy as in "
                             "training (agent_mpo.pretrained's default; the README's "
                             "figures)", "mean_action": "the policy's mean (load_actor's, "
                             "python -m eval's and the studies' default)"},
            "dtype": DTYPE_NOTE, "agents": agents}


# ------------------------------------------------------------------ the pages
def _ct(summary: dict | None) -> str:
    if summary is None:
        return "not measured"
    return f"{summary['ct']:.2f} ± {summary['ct_std']:.2f} ({summary['worlds']} worlds)"


def _delta(item: dict) -> str:
    memory = item["delta_mem"]
    if memory is None or "sampled_actions" not in memory:
        return "not yet measured"
    d = memory["sampled_actions"]
    text = f"{d['delta_mem']:.2f} ± {d['se']:.2f} SE ({d['worlds']} worlds)"
    if "mean_action" in memory:
        m = memory["mean_action"]
        text += f"; mean action {m['delta_mem']:.2f} ± {m['se']:.2f}"
    return text


def _probabilistic(item: dict) -> str:
    summary = item["ct_probabilistic"]
    if summary is None:
        return "not measured"
    p = summary["dropout_probability"]
    return (f"{_ct(summary['sampled_actions'])}, mean action "
            f"{_ct(summary['mean_action'])} (the third episode's expert flips with "
            f"probability {p * 1800:.3g}/1800 per step instead of leaving at the half)")


def _setting(item: dict) -> str:
    overrides = ", ".join(f"{k}={v}" for k, v in item["task_overrides"])
    return f"`{item['task']}` ({overrides}), ablation {item['ablation']}"


def render_readme(index: dict[str, Any]) -> str:
    """results/README.md: every shipped agent with its figures, from index.json."""
    lines = [
        "# Pretrained agents",
        "",
        "Made from `index.json` by `python -m agent_mpo.shipped --build`; do not edit.",
        "Each folder holds the agent's export (`agent.safetensors`: online parameters, "
        "dual variables and step counts, float32), its model card (`AGENT.md`), its "
        "training log and figures and its held-out CT files.",
        "",
        "```python",
        "import agent_mpo",
        f"actor = agent_mpo.pretrained()   # the best: {index['best']}, sampling its actions",
        "```",
        "",
        f"The best agent is **{index['best']}**: {index['best_by']}. Held-out CT is over "
        "every world recorded for the exported parameters (mean ± std over worlds), "
        "sampling actions as in training and with the policy's mean.",
        "",
        "| name | setting | steps (this stage) | hours (with parents) | CT, sampled | "
        "CT, mean action | Delta_mem | parent |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for item in index["agents"]:
        parent = item["parent"]
        lines.append(
            f"| [{item['name']}]({item['path']}/{CARD}) | {_setting(item)} | "
            f"{item['env_steps'] / 1e6:.2f} M ({item['stage_env_steps'] / 1e6:.2f} M) | "
            f"{item['hours']:.2f} ({item['total_hours']:.2f}) | "
            f"{_ct(item['ct']['sampled_actions'])} | {_ct(item['ct']['mean_action'])} | "
            f"{_delta(item)} | {parent['name'] or parent['path'] if parent else '-'} |")
    lines += ["", f"Storage: {index['dtype']}.", ""]
    return "\n".join(lines)


def render_card(item: dict[str, Any], index: dict[str, Any]) -> str:
    """A shipped agent's model card (AGENT.md), from its index entry."""
    parent = item["parent"]
    best = " (the best shipped agent)" if item["name"] == index["best"] else ""
    lines = [f"# {item['name']}{best}", "", item["summary"], "",
             "Made from `../index.json` by `python -m agent_mpo.shipped --build`; do not "
             "edit.", "",
             "```python", "import agent_mpo",
             f"actor = agent_mpo.pretrained({item['name']!r})   # samples its actions; "
             "deterministic=True acts with the mean", "```", "",
             "## Training", "",
             f"- Setting: {_setting(item)}, preset {item['preset']}.",
             f"- Steps: {item['env_steps']:,} environment steps in all, "
             f"{item['stage_env_steps']:,} in this stage.",
             f"- Hours: {item['hours']:.2f} in this stage, {item['total_hours']:.2f} with its "
             "parents (2-core CPU machine).",
             ("- Warm-started from: " + (f"`{parent['name']}` " if parent["name"] else "")
              + f"(`results/{parent['path']}`, {parent['checkpoint']}) at "
              f"{parent['env_steps']:,} environment steps." if parent
              else "- Trained from scratch."),
             f"- Exported from `{item['source_checkpoint']}` (not shipped: training states "
             f"live in ignored run folders), stored as {item['dtype']}.",
             "- Commands, in order:", ""]
    lines += [f"  {k}. `{command}`" for k, command in enumerate(item["command"], start=1)]
    lines += ["", "## Privileged in training", "",
              "The network takes only the LIDAR and the previous reward. In training it also "
              "read:" if item["privileged"] else "Nothing beyond the network's inputs (the "
              "LIDAR and the previous reward).", ""]
    lines += [f"- {p}" for p in item["privileged"]]
    lines += ["", "## Held-out CT", "",
              "Own setting (the bot as expert, world seeds from 9e8, never trained on), "
              "mean ± std over worlds:", "",
              f"- sampled actions (the README's mode): {_ct(item['ct']['sampled_actions'])}",
              f"- mean action: {_ct(item['ct']['mean_action'])}",
              f"- in the paper's probabilistic setting: {_probabilistic(item)}",
              f"- Delta_mem: {_delta(item)}", ""]
    if item["reproduce"]:
        r = item["reproduce"]
        lines += [f"World {r['seed']} with sampled actions (actor seed {r['actor_seed']}) "
                  f"gives CT {r['ct']:.4f} (E {r['expert']:g}, A_full {r['full']:g}, "
                  f"A_solo {r['solo']:g}, A_half {r['half']:g}); "
                  "tests/agent/test_pretrained.py reproduces it.", ""]
    lines += ["## Known limits", ""] + [f"- {limit}" for limit in item["limits"]] + [""]
    return "\n".join(lines)


def rendered(results: str | None = None) -> dict[str, str]:
    """{path: text} of index.json, README.md and every AGENT.md as --build writes them."""
    results = _results(results)
    index = build_index(results)
    out = {os.path.join(results, INDEX): json.dumps(index, indent=1, ensure_ascii=False) + "\n",
           os.path.join(results, README): render_readme(index)}
    for item in index["agents"]:
        out[os.path.join(results, item["path"], CARD)] = render_card(item, index)
    return out


def build(results: str | None = None) -> list[str]:
    """Writes index.json, README.md and the cards (each atomically); returns the paths."""
    written = []
    for path, text in rendered(results).items():
        tmp = path + ".tmp"
        with open(tmp, "w") as f:
            f.write(text)
        os.replace(tmp, path)
        written.append(path)
    return written


def out_of_date(results: str | None = None) -> list[str]:
    """The files --build would change."""
    stale = []
    for path, text in rendered(results).items():
        if not os.path.isfile(path) or open(path).read() != text:
            stale.append(path)
    return stale


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="The pretrained agents shipped in results/")
    parser.add_argument("--build", action="store_true",
                        help="rewrite results/index.json, README.md and every AGENT.md")
    parser.add_argument("--check", action="store_true",
                        help="exit 1 if --build would change a file")
    parser.add_argument("--results", default=None, help="the results folder (default: the "
                                                        "repository's)")
    args = parser.parse_args(argv)
    if args.build:
        for path in build(args.results):
            print(path)
        return 0
    if args.check:
        stale = out_of_date(args.results)
        for path in stale:
            print(f"out of date: {path}")
        return 1 if stale else 0
    index = load_index(args.results)
    for item in index["agents"]:
        mark = "  (best)" if item["name"] == index["best"] else ""
        print(f"{item['name']}: CT {_ct(item['ct']['sampled_actions'])} sampled, "
              f"{_ct(item['ct']['mean_action'])} mean action{mark}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
