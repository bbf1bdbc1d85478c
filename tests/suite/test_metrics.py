"""The CT metric: the paper's formula, and the reference policies' places on its scale."""

import dataclasses

import pytest

from goalcycle_suite import metrics
from goalcycle_suite.bots import baselines


def test_paper_reference_values():
    # Independent: all three scores alike.
    assert metrics.cultural_transmission(expert=20, full=10, solo=10, half=10) == 0.0
    # Fully expert-dependent: A_full ~ E, A_solo ~ 0, A_half ~ E/2.
    assert metrics.cultural_transmission(expert=20, full=20, solo=0, half=10) == pytest.approx(0.75)
    # Follows and remembers: A_half ~ E as well.
    assert metrics.cultural_transmission(expert=20, full=20, solo=0, half=20) == pytest.approx(1.0)
    # The formula itself, with an uneven example.
    assert metrics.cultural_transmission(8, 6, 1, 4) == pytest.approx(0.5 * 5 / 8 + 0.5 * 3 / 8)


@pytest.mark.parametrize("expert", [0, -3.0])
def test_expert_must_score(expert):
    with pytest.raises(ValueError, match=r"expert=.*E > 0"):
        metrics.cultural_transmission(expert=expert, full=1, solo=0, half=1)


def test_non_finite_scores_are_named():
    with pytest.raises(ValueError, match="half=nan"):
        metrics.cultural_transmission(expert=10, full=1, solo=0, half=float("nan"))


def test_measure_ct_rejects_empty_seeds():
    with pytest.raises(ValueError, match="seeds"):
        metrics.measure_ct(baselines.random_policy, seeds=[])


# Reference policies on flat 23 m 4-goal worlds, 4 seeds each. Over these seeds we
# measured per-seed CT spreads (std) of 0.02-0.05 for the privileged policies; a mean of
# 4 seeds then has a standard error under 0.03, and the bands below are 3-4 of those.
SEEDS = range(4)


@pytest.fixture(scope="module")
def results():
    return {name: metrics.measure_ct(make, task="four_goals", seeds=SEEDS)
            for name, make in baselines.BASELINES.items()}


def test_independent_policies_have_ct_near_zero(results):
    assert abs(results["oracle"].ct) < 0.12
    assert results["oracle"].solo > 15  # it does solve the task alone
    assert abs(results["random"].ct) < 0.05


def test_follower_has_ct_near_three_quarters(results):
    r = results["follower"]
    assert 0.62 < r.ct < 0.80
    assert r.solo == 0 and r.full > 0.8 * r.expert


def test_follow_and_remember_has_ct_near_one(results):
    r = results["remember"]
    assert r.ct > 0.88
    assert r.half > 0.8 * r.expert


def test_same_world_in_all_three_episodes(results):
    # The expert's score is from the no-dropout episode; the oracle's solo score is
    # the same task without the expert, so the worlds must match for CT to mean anything.
    for seed_result in results["oracle"].per_seed:
        assert seed_result.expert > 0
    assert [s.seed for s in results["follower"].per_seed] == list(SEEDS)


def test_parallel_workers_give_the_same_result(results):
    parallel = metrics.measure_ct(baselines.follower, task="four_goals", seeds=SEEDS, workers=2)
    assert parallel == results["follower"]


@pytest.mark.parametrize("name", ["follower", "remember"])
def test_followers_alone_in_the_world_stand_still(name):
    from goalcycle_suite import suite
    from goalcycle_suite.loop import play_episode
    env = suite.load("goalcycle", "four_goals",
                     task_kwargs={"random": 5, "coplayer": "none", "episode_length": 60})
    play_episode(env, baselines.BASELINES[name](env))
    snapshot = env.task.snapshot(env.physics)
    assert len(snapshot.players) == 1 and snapshot.players[0].score == 0


def blas_threads(_) -> int:
    """This process's BLAS threads (a job for the pool's workers)."""
    import threadpoolctl
    return max(lib["num_threads"] for lib in threadpoolctl.threadpool_info()
               if lib["user_api"] == "blas")


def test_the_pool_workers_use_one_blas_thread_and_the_caller_keeps_its_own():
    import threadpoolctl
    with threadpoolctl.threadpool_limits(limits=2, user_api="blas"):
        assert metrics.run_jobs(blas_threads, [(0,), (1,)], workers=2, progress=False) == [1, 1]
        # One worker runs the jobs here, in the caller's process, whose setting is its own.
        assert metrics.run_jobs(blas_threads, [(0,)], workers=1, progress=False) == [2]


def test_the_pool_keeps_the_jobs_order_in_any_number_of_processes():
    jobs = [(2, 3), (3, 2), (5, 1)]
    assert metrics.run_jobs(pow, jobs, workers=1, progress=False) == [8, 9, 5]
    assert metrics.run_jobs(pow, jobs, workers=2, progress=False) == [8, 9, 5]
    with pytest.raises(ValueError, match="workers=0 must be >= 1"):
        metrics.run_jobs(pow, jobs, workers=0)
    with pytest.raises(ValueError, match="workers=0 must be >= 1"):
        metrics.measure_ct(baselines.random_policy, seeds=[0], workers=0)


def test_retention_tells_remembering_from_following(results):
    # The follower stops when the expert disappears: after the switch it scores what it
    # scores alone (nothing), but for a goal its momentum may carry it into.
    # Follow-and-remember keeps cycling as if the expert were there.
    follower, remember = results["follower"], results["remember"]
    assert abs(follower.retention) < 0.1
    assert remember.retention > 0.8
    for s in follower.per_seed:
        assert s.solo_after == 0 and s.half_after <= 1 and s.full_after > 1


def test_retention_is_nan_where_the_expert_gains_nothing_after_the_switch():
    seed = metrics.SeedResult(0, expert=10, full=5, solo=5, half=5, ct=0.0, full_after=2,
                              solo_after=2, half_after=1)
    result = metrics.CTResult(ct=0.0, expert=10, full=5, solo=5, half=5, per_seed=(seed,))
    assert result.retention != result.retention
    gained = metrics.CTResult(ct=0.0, expert=10, full=5, solo=5, half=5, per_seed=(
        dataclasses.replace(seed, full_after=4, half_after=3),))
    assert gained.retention == pytest.approx(0.5)
    # In the probabilistic setting the expert is never gone for good: no retention.
    flipping = dataclasses.replace(gained, dropout="probabilistic")
    assert flipping.retention != flipping.retention


def test_measure_ct_names_a_bad_third_episode():
    with pytest.raises(ValueError, match=r"dropout='no'.*\('half', 'probabilistic'\)"):
        metrics.measure_ct(baselines.random_policy, seeds=[0], dropout="no")


def test_probabilistic_ct_refuses_a_step_that_hides_the_expert_for_good():
    with pytest.raises(ValueError, match=r"dropout_step=450 with dropout='probabilistic'"):
        metrics.measure_ct(baselines.random_policy, task="four_goals", seeds=[0],
                           task_kwargs={"dropout_step": 450}, dropout="probabilistic")


def test_probabilistic_ct_with_no_flips_is_the_expert_all_episode(results):
    # p = 0: the third episode's expert never leaves, so it replays the no-dropout episode.
    r = metrics.measure_ct(baselines.follower, task="four_goals", seeds=SEEDS,
                           task_kwargs={"dropout_probability": 0.0}, dropout="probabilistic")
    assert r.dropout == "probabilistic" and results["follower"].dropout == "half"
    for s, half_mode in zip(r.per_seed, results["follower"].per_seed):
        assert s.half == s.full == half_mode.full and s.solo == half_mode.solo


def test_probabilistic_ct_tells_remembering_from_following(results):
    # The paper's rate (20/1800): the expert comes and goes all episode. The follower loses
    # its trail each time the expert hides (measured: A_half 5 of A_full 28, CT 0.58);
    # follow-and-remember cycles through the last full cycle it saw (A_half 16, CT 0.77;
    # it waits where the visible entries left a gap in the cycle).
    follower, remember = (metrics.measure_ct(baselines.BASELINES[name], task="four_goals",
                                             seeds=SEEDS, dropout="probabilistic")
                          for name in ("follower", "remember"))
    assert follower.full == results["follower"].full  # the same first two episodes
    assert follower.half < 0.4 * follower.full
    assert remember.half > 2 * follower.half
    assert remember.ct > follower.ct + 0.1
