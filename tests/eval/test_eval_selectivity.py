"""Selective social learning: several co-players with roles (TaskParams.coplayer_roles),
route-cycle attribution, and the `selectivity` evaluation section (issue 15 item 2)."""

import numpy as np
import pytest

from goalcycle_suite import suite
from goalcycle_suite.bots.baselines import Follower
from goalcycle_suite.coplayers import PrivilegedActor
from goalcycle_suite.params import TaskParams
from goalcycle_suite.coplayers import default_coplayers

from eval import selectivity
from eval.common import PolicySpec, Settings


def test_roles_are_checked_and_build_the_bots():
    with pytest.raises(ValueError, match=r"coplayer_roles=\('expert',\) names 1 roles; "
                                         r"num_coplayers=2"):
        TaskParams(num_coplayers=2, coplayer_roles=("expert",))
    with pytest.raises(ValueError, match=r"\['teacher'\] not among"):
        TaskParams(num_coplayers=1, coplayer_roles=["teacher"])
    with pytest.raises(ValueError, match="needs num_goals >= 4"):
        TaskParams(num_goals=3, num_coplayers=2, coplayer_roles=("expert", "wrong"))
    with pytest.raises(ValueError, match="distractor_noise=2"):
        TaskParams(distractor_noise=2)
    params = TaskParams(num_coplayers=4, coplayer_roles=["expert", "wrong", "noisy", "random"])
    assert params.coplayer_roles == ("expert", "wrong", "noisy", "random")
    bots = default_coplayers(params)
    assert [b.noise for b in bots] == [0.0, 0.0, 0.5, 1.0]


def test_route_cycles_credit_each_route_on_its_own():
    routes = [(0, 1, 2, 3), (0, 2, 1, 3), None]
    entries = [(s, g) for s, g in enumerate([0, 1, 2, 3, 0, 2, 1, 3, 0, 0, 1, 2, 3, 0])]
    cycles = selectivity.route_cycles(entries, routes)
    assert cycles == [(4, 0), (7, 1), (12, 0)]  # runs may start on a shared edge
    s = selectivity.shares(cycles, 3, first=5)
    assert s["cycles"] == [1, 1, 0] and s["shares"] == [0.5, 0.5, 0.0]
    assert selectivity.shares([], 2)["shares"] == [None, None]


def test_training_with_distractor_experts_through_task_kwargs():
    env = suite.load("goalcycle", "five_goals", task_kwargs={
        "random": 3, "episode_length": 60, "num_coplayers": 3,
        "coplayer_roles": ("expert", "wrong", "random")})
    timestep = env.reset()
    while not timestep.last():
        timestep = env.step(np.zeros(5))
    assert env.task.num_players == 4
    bots = env.task.coplayers
    assert bots[1].route not in env.task.snapshot(env.physics).orders
    env.close()


def _follow_player(player):
    return lambda env: PrivilegedActor(env, Follower(remember=True, expert=player))


def test_the_attribution_finds_whom_a_policy_follows():
    """A follow-and-remember that follows the wrong co-player (player 2) is credited to
    it; the usual one (player 1) to the expert. Same seed, same result."""
    import eval.policies as policies
    spec = PolicySpec("reference", "remember", "remember")
    length, roles = 1200, ("expert", "wrong")
    results = {}
    for player in (1, 2):
        policies._FACTORIES[("reference", "remember")] = _follow_player(player)
        try:
            runs = [selectivity.play_episode(spec, "four_goals", 900_600_007, length, roles,
                                             d, "half") for d in (0, 1)]
            again = selectivity.play_episode(spec, "four_goals", 900_600_007, length, roles,
                                             0, "half")
        finally:
            policies._FACTORIES.clear()
        assert again == runs[0]
        following = selectivity.summarise_following(runs * 1)["wrong"]["phases"]
        results[player] = following["dropout half, after dropout"]
    assert results[1]["shares"][0] == 1.0 and results[1]["total"] >= 2
    assert results[2]["shares"][1] == 1.0 and results[2]["total"] >= 2


def test_the_section_on_the_reference_policies(tmp_path):
    settings = Settings(quick=True, trial_steps=300, progress=False, recordings_per_section=0)
    remember = selectivity.run(PolicySpec("reference", "remember", "remember"), settings,
                               str(tmp_path))
    following = remember.numbers["following"]
    assert set(following) == set(selectivity.DISTRACTOR_SETS)
    for name, entry in following.items():
        for phase, cell in entry["phases"].items():
            if cell["total"]:
                assert cell["shares"][0] == 1.0, (name, phase)  # it follows player 1
    assert remember.numbers["ct"]["alone"]["CT"]["mean"] > 0.6
    for figure in remember.figures:
        assert (tmp_path / figure).stat().st_size > 1000
    text, figures = selectivity.compare({"a": remember, "b": remember}, str(tmp_path))
    assert "expert + all" in text and (tmp_path / figures[0]).exists()


def test_run_py_set_trains_with_distractor_experts():
    from agent_mpo.acting_loop import load_training_env
    from agent_mpo.adr import Assignment
    from agent_mpo.config import get_config, parse_overrides
    config = get_config("smoke")
    config = config.replace(**parse_overrides(
        ["task.num_coplayers=3", 'task.coplayer_roles=["expert","noisy","random"]'], config))
    env = load_training_env(config, Assignment(0, 5, config.task_kwargs(), None, 1))
    assert [b.noise for b in env.task.coplayers] == [0.0, 0.5, 1.0]
    env.close()
