"""Path or order? Goal relocation after dropout (opt-in TaskParams.relocation), the path
replayer reference policy and the `relocation` evaluation section (issue 15 item 1)."""

import numpy as np
import pytest

from goalcycle_suite import suite
from goalcycle_suite.arenas.layout import relocate_goals, sample_layout
from goalcycle_suite.bots.baselines import ANALYSIS_BASELINES, BASELINES
from goalcycle_suite.params import TaskParams

from eval import relocation
from eval.common import PolicySpec, Settings


def test_relocation_parameters_are_checked():
    with pytest.raises(ValueError, match=r"relocation='moved' is not one of"):
        TaskParams(relocation="moved")
    with pytest.raises(ValueError, match=r"relocation_step=100 must be None or an integer"):
        TaskParams(relocation="new_positions", relocation_step=100, episode_length=100)
    assert TaskParams().relocation_at is None
    assert TaskParams(relocation="new_positions", episode_length=100).relocation_at == 51
    assert TaskParams(relocation="permuted_colours", dropout_step=20).relocation_at == 21
    assert TaskParams(relocation="permuted_colours", relocation_step=5).relocation_at == 6


@pytest.mark.parametrize("num_goals", [4, 5, 6])
def test_relocated_goals_keep_clear_and_the_permutation_breaks_the_old_path(num_goals):
    params = TaskParams(world_size=23.0, num_goals=num_goals)
    layout = sample_layout(params, np.random.default_rng(num_goals), 2)
    r = params.goal_radius
    players = np.array([[0.0, 0.0], [5.0, -5.0]])
    moved = relocate_goals(layout, "new_positions", players, np.random.default_rng(1))
    new, old = moved.goal_positions[:, :2], layout.goal_positions[:, :2]
    assert np.all(np.linalg.norm(new[:, None] - old[None], axis=-1) >= 2 * r)
    assert np.all(np.linalg.norm(new[:, None] - players[None], axis=-1) > r)
    assert moved.orders == layout.orders
    np.testing.assert_array_equal(moved.goal_color_ids, layout.goal_color_ids)
    permuted = relocate_goals(layout, "permuted_colours", players, np.random.default_rng(2))
    # Every goal is at another goal's old position ...
    match = [int(np.argmin(np.linalg.norm(old - p, axis=1))) for p in permuted.goal_positions[:, :2]]
    assert sorted(match) == list(range(num_goals)) and all(m != g for g, m in enumerate(match))
    # ... and the old path now visits the goals in no rewarding order.
    holder = {m: g for g, m in enumerate(match)}
    visited = tuple(holder[k] for k in layout.orders[0])
    edges = lambda o: frozenset(zip(o, o[1:] + o[:1]))
    assert edges(visited) not in {edges(o) for o in layout.orders}
    with pytest.raises(ValueError, match="relocation mode='sideways'"):
        relocate_goals(layout, "sideways", players, np.random.default_rng(0))


def _episode(relocation, seed=900_000_123, length=400, make=BASELINES["remember"]):
    env = suite.load("goalcycle", "four_goals", task_kwargs={
        "random": seed, "episode_length": length, "dropout": "half", "relocation": relocation})
    timestep = env.reset()
    actor = make(env)
    actor.observe_first(timestep)
    positions, goals = [], []
    while not timestep.last():
        action = actor.select_action(timestep.observation)
        timestep = env.step(action)
        actor.observe(action, timestep)
        snapshot = env.task.snapshot(env.physics)
        positions.append(np.array([p.position for p in snapshot.players]))
        goals.append(np.array(snapshot.goal_positions))
    env.close()
    return np.array(positions), np.array(goals)


def test_the_goals_move_as_the_expert_drops_out_and_the_episode_before_is_unchanged():
    base_positions, base_goals = _episode("none")
    for mode in ("new_positions", "permuted_colours"):
        positions, goals = _episode(mode)
        # States 1..200 (rows 0..199) are the unrelocated episode's, bit for bit.
        np.testing.assert_array_equal(positions[:200], base_positions[:200])
        np.testing.assert_array_equal(goals[:200], base_goals[:200])
        assert not np.allclose(goals[200], base_goals[200])  # state 201: moved
        assert np.all(goals[200:] == goals[200])
        again_positions, again_goals = _episode(mode)  # same seed, same episode
        np.testing.assert_array_equal(again_positions, positions)
        np.testing.assert_array_equal(again_goals, goals)


def test_a_recording_carries_the_move(tmp_path):
    from goalcycle_suite.recording import RecordingEnvironment, read_trajectory
    env = suite.load("goalcycle", "four_goals", task_kwargs={
        "random": 900_000_321, "episode_length": 300, "dropout": "half",
        "relocation": "permuted_colours"})
    env = RecordingEnvironment(env, str(tmp_path / "ep{episode}.mcap"))
    timestep = env.reset()
    actor = BASELINES["remember"](env)
    actor.observe_first(timestep)
    while not timestep.last():
        timestep = env.step(actor.select_action(timestep.observation))
    snapshot = env.task.snapshot(env.physics)
    env.close()
    trajectory = read_trajectory(str(tmp_path / "ep0.mcap"))
    assert len(trajectory.goal_moves) == 1 and trajectory.goal_moves[0][0] == 151
    np.testing.assert_allclose(trajectory.goal_positions_at(300), snapshot.goal_positions)
    assert not np.allclose(trajectory.goal_positions_at(150), snapshot.goal_positions)
    np.testing.assert_allclose(trajectory.scores[-1], [p.score for p in snapshot.players])
    # The recorded rewards are the task's: score differences agree with the entries.
    assert trajectory.player_rewards.sum(axis=0).tolist() == trajectory.scores[-1].tolist()


@pytest.fixture(scope="module")
def reference_results():
    settings = Settings(trial_steps=600, progress=False, recordings_per_section=0)
    out = {}
    for name in ("remember", "path"):
        spec = PolicySpec("reference", name, name)
        out[name] = relocation.summarise(
            [relocation.play_world(*job) for job in relocation.jobs(spec, settings, 2)])
    return out


def test_remember_keeps_scoring_when_the_goals_move(reference_results):
    table = reference_results["remember"]["table"]
    assert table["none"]["after"]["mean"] > 3
    for condition in ("new_positions", "permuted_colours"):
        assert table[condition]["relative"] > 0.6, (condition, table[condition])


def test_the_path_replayer_scores_like_remember_but_not_when_the_goals_move(reference_results):
    table = reference_results["path"]["table"]
    remember = reference_results["remember"]["table"]
    assert table["none"]["after"]["mean"] > 0.7 * remember["none"]["after"]["mean"]
    for condition in ("new_positions", "permuted_colours"):
        assert table[condition]["relative"] < 0.2, (condition, table[condition])


def test_the_section_writes_figures_and_numbers(tmp_path):
    settings = Settings(quick=True, trial_steps=100, progress=False, recordings_per_section=1)
    result = relocation.run(PolicySpec("reference", "path", "path replayer"), settings,
                            str(tmp_path), worlds=1)
    assert set(result.numbers["table"]) == set(relocation.CONDITIONS)
    assert len(result.figures) == 2 + len(relocation.CONDITIONS)
    for figure in result.figures:
        assert (tmp_path / figure).stat().st_size > 1000
    assert len(result.recordings) == 1 and (tmp_path / result.recordings[0]).exists()
    assert "relative to no relocation" in result.markdown
    text, figures = relocation.compare({"path": result, "again": result}, str(tmp_path))
    assert "| path |" in text and (tmp_path / figures[0]).exists()
    assert "path" in ANALYSIS_BASELINES
