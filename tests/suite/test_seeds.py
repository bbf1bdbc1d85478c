"""goalcycle_suite.seeds owns the world-seed ranges: training, held-out evaluation and
probe worlds never overlap, and every user takes the ranges from there."""

from __future__ import annotations

import ast
import pathlib

import pytest

from goalcycle_suite import seeds

ROOT = pathlib.Path(__file__).resolve().parents[2]
SOURCES = ("goalcycle_suite", "agent_mpo", "eval", "benchmarks")
BOUNDS = {seeds.TRAINING_SEED_LIMIT, seeds.HELD_OUT_SEED_MIN, seeds.PROBE_SEED_MIN,
          seeds.PROBE_SEED_MAX}


def test_the_ranges_keep_their_values_and_do_not_overlap():
    assert (seeds.TRAINING_SEED_LIMIT, seeds.HELD_OUT_SEED_MIN, seeds.PROBE_SEED_MIN,
            seeds.PROBE_SEED_MAX) == (800_000_000, 900_000_000, 10**9, 2**32 - 1)
    ordered = (seeds.TRAINING_SEEDS, seeds.HELD_OUT_SEEDS, seeds.PROBE_SEEDS)
    assert seeds.TRAINING_SEEDS.start == 0
    for lower, upper in zip(ordered, ordered[1:]):
        assert len(lower) > 0 and lower.stop <= upper.start
    assert seeds.HELD_OUT_SEEDS.stop == seeds.PROBE_SEED_MIN  # held out: everything up to the probes
    assert seeds.PROBE_SEEDS[-1] == seeds.PROBE_SEED_MAX  # np.random.RandomState's largest seed


@pytest.mark.parametrize("seed, probe", [(0, False), (seeds.TRAINING_SEED_LIMIT - 1, False),
                                         (seeds.HELD_OUT_SEED_MIN, False),
                                         (seeds.PROBE_SEED_MIN - 1, False),
                                         (seeds.PROBE_SEED_MIN, True),
                                         (seeds.PROBE_SEED_MAX, True)])
def test_only_probe_seeds_are_refused_outside_the_probes(seed, probe):
    assert seeds.is_probe_seed(seed) is probe
    if probe:
        with pytest.raises(ValueError, match="reserved for the probe tasks"):
            seeds.check_training_seed(seed)
    else:
        assert seeds.check_training_seed(seed) == seed


def test_every_user_takes_the_ranges_from_seeds():
    # `is`: the very objects of goalcycle_suite.seeds, not equal values defined again.
    from agent_mpo import adr, held_out_ct
    from eval.__main__ import build_parser
    from eval.common import Settings
    from goalcycle_suite import probes
    assert adr.WORLD_SEED_LIMIT is seeds.TRAINING_SEED_LIMIT
    assert held_out_ct.FIRST_HELD_OUT_SEED is seeds.HELD_OUT_SEED_MIN
    assert Settings().seed_base is seeds.HELD_OUT_SEED_MIN
    assert build_parser().parse_args(["report", "--policy", "random", "--out", "x"]) \
        .seed_base is seeds.HELD_OUT_SEED_MIN
    assert probes.PROBE_SEED_MIN is seeds.PROBE_SEED_MIN
    assert probes.PROBE_SEED_MAX is seeds.PROBE_SEED_MAX
    assert probes.check_training_seed is seeds.check_training_seed
    assert probes.is_probe_seed is seeds.is_probe_seed


def _constant(node):
    """The value of a constant integer expression (10**9, 2**32 - 1), else None."""
    if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)) \
            and not isinstance(node.value, bool):
        return node.value
    if isinstance(node, ast.BinOp):
        left, right = _constant(node.left), _constant(node.right)
        if left is None or right is None:
            return None
        operations = {ast.Add: lambda a, b: a + b, ast.Sub: lambda a, b: a - b,
                      ast.Mult: lambda a, b: a * b, ast.Pow: lambda a, b: a ** b}
        operation = operations.get(type(node.op))
        return None if operation is None else operation(left, right)
    return None


def test_no_other_module_defines_a_seed_bound():
    """No assignment or default argument outside seeds.py is a range bound's value."""
    found = []
    for package in SOURCES:
        for path in sorted((ROOT / package).rglob("*.py")):
            if path == ROOT / "goalcycle_suite" / "seeds.py":
                continue
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                values = []
                if isinstance(node, (ast.Assign, ast.AnnAssign)) and node.value is not None:
                    values = [node.value]
                elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    values = node.args.defaults + [d for d in node.args.kw_defaults if d]
                elif isinstance(node, ast.keyword) and node.arg == "default":
                    values = [node.value]  # argparse defaults
                for value in values:
                    if _constant(value) in BOUNDS:
                        found.append(f"{path.relative_to(ROOT)}:{value.lineno}")
    assert not found, f"seed range bounds defined outside goalcycle_suite.seeds: {found}"
