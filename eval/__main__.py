"""`python -m eval`: the evaluation report and each of its sections.

    python -m eval report --checkpoint runs/medal --out reports/medal
    python -m eval report --policy remember --out reports/remember --quick
    python -m eval ct --policy follower --out reports/follower_ct --workers 2
    python -m eval memory --checkpoint runs/medal --worlds 48 --out runs/medal/memory
"""

from __future__ import annotations

import argparse
import os
import sys

from eval.common import REFERENCE_POLICIES, SEED_ROOM, TRIAL_STEPS, Settings
from eval.parallel import default_workers
from eval.report import SECTIONS, build_report
from goalcycle_suite.seeds import HELD_OUT_SEED_MIN, PROBE_SEED_MIN

MAX_SEED_BASE = PROBE_SEED_MIN - SEED_ROOM

SECTION_HELP = {
    "ct": "cultural transmission on the probe sets (human-proxy and bot experts)",
    "recall": "score per 900-step trial after the expert has dropped out",
    "generalisation": "normalised score over world, game and expert space",
    "fidelity": "the two-option test and the paper's trajectory conditions",
    "neural": "linear probes of the agent's beliefs: social and goal neurons",
    "relocation": "path or order: the goals move after the expert drops out",
    "selectivity": "whom it learns from: several co-players, one rewarding",
    "memory": "Delta_mem: the score after the expert left, shown minus never shown, "
              "with controls and the reference policies beside it",
}


def _integer(flag: str, low: int, high: int | None = None):
    def parse(text: str) -> int:
        allowed = f">= {low}" if high is None else f"in [{low}, {high}]"
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{text!r} is not an integer; {flag} takes an integer {allowed}") from None
        if value < low or (high is not None and value > high):
            raise argparse.ArgumentTypeError(f"{value} is out of range; {flag} takes an "
                                             f"integer {allowed}")
        return value
    return parse


def _names(flag: str, allowed: tuple[str, ...]):
    def parse(text: str) -> tuple[str, ...]:
        names = tuple(n.strip() for n in text.split(",") if n.strip())
        if not names:
            raise argparse.ArgumentTypeError(
                f"{text!r} names nothing; {flag} takes a comma-separated list of "
                f"{', '.join(allowed)}")
        for name in names:
            if name not in allowed:
                raise argparse.ArgumentTypeError(
                    f"{name!r} (in {text!r}) is not allowed; {flag} takes a comma-separated "
                    f"list of {', '.join(allowed)}")
        if len(set(names)) != len(names):
            raise argparse.ArgumentTypeError(f"{text!r} names a value twice; {flag} takes "
                                             f"each of {', '.join(allowed)} at most once")
        return names
    return parse


def _world_size(text: str) -> float:
    from goalcycle_suite.params import RANGES
    low, high = RANGES["world_size"]
    try:
        value = float(text)
    except ValueError:
        value = None
    if value is None or not low <= value <= high:
        raise argparse.ArgumentTypeError(f"{text!r} is not allowed; --world-size takes metres, "
                                         f"a number in [{low:g}, {high:g}]")
    return value


def _add_memory(parser: argparse.ArgumentParser) -> None:
    from eval.memory import DEFAULT_TASK, DEFAULT_WORLDS, MAX_WORLDS, QUICK_WORLDS
    from goalcycle_suite.suite import TASKS
    parser.add_argument("--worlds", metavar="N", type=_integer("--worlds", 1, MAX_WORLDS),
                        default=None,
                        help=f"held-out worlds, each played in four paired episodes per "
                             f"policy (default {DEFAULT_WORLDS}, --quick {QUICK_WORLDS})")
    parser.add_argument("--task", choices=sorted(TASKS), default=None,
                        help="the task measured instead of the setting the agent trained in "
                             f"(a checkpoint's run's task; for --policy {DEFAULT_TASK})")
    parser.add_argument("--world-size", metavar="M", type=_world_size, default=None,
                        help="the world's side in metres instead of the trained setting's "
                             "(a checkpoint's run's; for --policy 16)")


def _checkpoint(text: str) -> str:
    if not os.path.exists(text):
        raise argparse.ArgumentTypeError(
            f"{text!r}: no such file or folder; --checkpoint takes an agent checkpoint "
            "file (checkpoint_*.safetensors) or a training logdir")
    return text


def _expert_checkpoint(text: str) -> str:
    if not os.path.exists(text):
        raise argparse.ArgumentTypeError(
            f"{text!r}: no such file or folder; --expert-checkpoint takes an agent "
            "checkpoint file (checkpoint_*.safetensors) or a training logdir")
    return text


def _units(text: str) -> tuple[int, ...]:
    try:
        units = tuple(int(u) for u in text.split(",") if u.strip())
    except ValueError:
        units = None
    if units is None or any(u < 0 for u in units):
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected comma-separated belief unit indices (integers >= 0), e.g. "
            "17,42")
    return units


def _add_common(parser: argparse.ArgumentParser) -> None:
    who = parser.add_mutually_exclusive_group(required=True)
    who.add_argument("--checkpoint", metavar="PATH", type=_checkpoint,
                     help="an agent checkpoint file or a training logdir (its newest good "
                          "checkpoint); the agent acts with its policy's mean")
    who.add_argument("--policy", choices=REFERENCE_POLICIES,
                     help="a reference policy instead of an agent: random, oracle (solo, knows "
                          "the order), follower (follows, no memory), remember "
                          "(follow-and-remember), path (follows, then replays the places the expert "
                          "went to: eval relocation's path-replaying reference)")
    parser.add_argument("--out", metavar="DIR", required=True,
                        help="output folder: report.md, report.html, report.json, figures/, "
                             "recordings/ (created; files in it are overwritten)")
    parser.add_argument("--quick", action="store_true",
                        help="smoke size: one or two worlds per table cell, 2x2 grids, short "
                             "recordings (about a minute for a reference policy on one core)")
    parser.add_argument("--workers", metavar="N", type=_integer("--workers", 1),
                        default=default_workers(),
                        help="episodes run in N processes; results do not depend on N "
                             f"(default: every available core, here {default_workers()})")
    parser.add_argument("--baselines", metavar="LIST", type=_names("--baselines", REFERENCE_POLICIES),
                        default=(),
                        help="comma-separated reference policies to evaluate beside the policy "
                             f"and compare in every table ({', '.join(REFERENCE_POLICIES)})")
    parser.add_argument("--seed-base", metavar="N", type=_integer("--seed-base", 0, MAX_SEED_BASE),
                        default=HELD_OUT_SEED_MIN,
                        help=f"first held-out world seed (default {HELD_OUT_SEED_MIN}); the "
                             f"sections draw up to {SEED_ROOM:,} seeds above it, all below the "
                             f"probes' reserved range ({PROBE_SEED_MIN:,} on)")
    parser.add_argument("--trial-steps", metavar="N", type=_integer("--trial-steps", 1, TRIAL_STEPS),
                        default=TRIAL_STEPS,
                        help=f"steps per trial (default the paper's {TRIAL_STEPS}); every "
                             "episode is a number of trials, so smaller values shrink all of "
                             "them (smoke tests)")
    parser.add_argument("--recordings", metavar="N", type=_integer("--recordings", 0),
                        default=2, help="recorded episodes (MCAP) per section (default 2)")
    parser.add_argument("--expert-checkpoint", metavar="PATH", type=_expert_checkpoint,
                        default=None,
                        help="a trained agent (checkpoint file or logdir) as an expert: the "
                             "ct section adds the condition 'agent expert, held-out worlds' "
                             "(the held-out bot worlds with this agent driving the expert)")
    parser.add_argument("--belief-neurons", metavar="LIST", type=_units, default=(),
                        help="comma-separated belief units (e.g. the neural section's social "
                             "neurons) whose activations the agent's recordings carry on "
                             "/belief/neurons (with --checkpoint)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m eval",
        description="Evaluate an agent checkpoint or a reference policy on GoalCycle3D: "
                    "the paper's CT on probe tasks, recall, generalisation, fidelity and "
                    "neural probes, written as a Markdown/HTML report with JSON numbers, "
                    "PNG figures and MCAP recordings.")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    report = commands.add_parser(
        "report", help="every section (or --sections) in one report",
        description="Run the chosen sections and write one report.")
    _add_common(report)
    report.set_defaults(command_parser=report)
    report.add_argument("--sections", metavar="LIST", type=_names("--sections", SECTIONS),
                        default=SECTIONS,
                        help=f"comma-separated sections to run, in order (default all: "
                             f"{', '.join(SECTIONS)})")
    for name in SECTIONS:
        sub = commands.add_parser(name, help=SECTION_HELP[name],
                                  description=f"The {name} section alone: "
                                              f"{SECTION_HELP[name]}.")
        _add_common(sub)
        if name == "memory":
            _add_memory(sub)
        sub.set_defaults(command_parser=sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from agent_mpo.process_settings import limit_blas_threads
    limit_blas_threads()  # agents act one observation at a time (this process only)
    # (eval.parallel.run_jobs's worker processes set their own one BLAS thread.)
    if args.command is None:
        parser.print_help(sys.stderr)
        parser.exit(2, "\npython -m eval: error: name a command: report or one of "
                       f"{', '.join(SECTIONS)}\n")
    command = args.command_parser
    if args.command == "report":
        sections = args.sections
    else:
        sections = (args.command,)
    if args.policy is not None and args.policy in args.baselines:
        command.error(f"--baselines {','.join(args.baselines)}: {args.policy!r} is the policy "
                      f"under test; choose baselines from the others of "
                      f"{', '.join(REFERENCE_POLICIES)}")
    from eval import policies
    try:
        policy = policies.from_arguments(args.checkpoint, args.policy, args.belief_neurons)
        settings = Settings(quick=args.quick, workers=args.workers, seed_base=args.seed_base,
                            progress=not args.no_progress, recordings_per_section=args.recordings,
                            trial_steps=args.trial_steps,
                            expert_checkpoint=args.expert_checkpoint)
    except ValueError as error:
        command.error(str(error))
    if args.expert_checkpoint is not None:
        try:
            import agent_mpo
            agent_mpo.expert_coplayer(args.expert_checkpoint)
        except Exception as error:  # noqa: BLE001 - any failure to load is the user's input
            command.error(f"--expert-checkpoint {args.expert_checkpoint!r}: not a readable "
                          f"agent checkpoint ({type(error).__name__}: {error})")
    if policy.kind == "checkpoint":
        try:
            policies.factory(policy)  # load it here, so a bad file fails with its name
        except Exception as error:  # noqa: BLE001 - any failure to load is the user's input
            command.error(f"--checkpoint {args.checkpoint!r}: not a readable agent checkpoint "
                          f"({type(error).__name__}: {error})")
    section_options = {}
    if "memory" in sections:
        from eval import memory
        try:  # one setting for the policy and its baselines: the same worlds
            section_options["memory"] = {"config": memory.config_for(
                policy, settings, getattr(args, "worlds", None), getattr(args, "task", None),
                getattr(args, "world_size", None))}
        except (ValueError, TypeError) as error:
            command.error(f"memory: {error}")
    report = build_report(policy, settings, args.out, sections, args.baselines,
                          section_options=section_options)
    print(f"report: {os.path.join(args.out, report['files']['markdown'])}")
    if report["files"]["html"]:
        print(f"html:   {os.path.join(args.out, report['files']['html'])}")
    print(f"json:   {os.path.join(args.out, report['files']['json'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
