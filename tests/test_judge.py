"""The behavioural judge on hand-made candidates: the reference passes; a missing sub-goal, an inverted
reward and a policy without repulsion fail, each for the right reason; other constants pass."""

from __future__ import annotations

import numpy as np
import pytest

from lamarl.functions.bundle import read_sources, resolve_bundle
from lamarl.functions.judge import (
    KAPPA_MIN,
    Judge,
    JudgeConfig,
    cohen_kappa,
    flip_collision,
    flip_interior,
    flip_region,
    probe_pass_rate,
    recenter_cells,
    reference_logic,
)


@pytest.fixture(scope="module")
def judge():
    return Judge("paper", JudgeConfig(closed_loop_steps=60, flips_per_goal=12))


@pytest.fixture(scope="module")
def paper():
    return read_sources(resolve_bundle("paper"))


def test_reference_passes_in_both_modes(judge, paper):
    verdict = judge.judge_sources(*paper, "batched")
    assert verdict.passed and verdict.kappa == 1.0 and verdict.reasons == []
    assert verdict.flip_agreement == {"region": 1.0, "collision": 1.0, "interior": 1.0}
    assert min(verdict.probes.values()) == 1.0 and verdict.coverage == pytest.approx(verdict.reference_coverage)
    assert judge.judge_bundle("paper-robot").passed


def test_missing_sub_goal_fails(judge, paper):
    policy, reward = paper
    no_collision_check = reward.replace("in_region & no_collision & at_interior", "in_region & at_interior")
    verdict = judge.judge_sources(policy, no_collision_check, "batched")
    assert not verdict.passed and verdict.flip_agreement["collision"] == 0.0
    assert verdict.flip_agreement["region"] == 1.0 and verdict.flip_agreement["interior"] == 1.0
    assert any("'collision' sub-goal" in r for r in verdict.reasons)


def test_inverted_reward_fails(judge, paper):
    policy, reward = paper
    inverted = reward.replace(
        "return (in_region & no_collision & at_interior)", "return 1.0 - (in_region & no_collision & at_interior)"
    )
    verdict = judge.judge_sources(policy, inverted, "batched")
    assert not verdict.passed and verdict.kappa < 0 < KAPPA_MIN
    assert any("Cohen's kappa" in r for r in verdict.reasons)


def test_policy_without_repulsion_fails(judge, paper):
    policy, reward = paper
    no_repulsion = policy.replace("attraction + repulsion + synchronization", "attraction + synchronization")
    verdict = judge.judge_sources(no_repulsion, reward, "batched")
    assert not verdict.passed and verdict.probes["repulsion"] == 0.0 and verdict.probes["attraction"] == 1.0
    assert any("'repulsion' skill" in r for r in verdict.reasons)


def test_other_constants_are_the_same_logic(judge, paper):
    policy, reward = paper
    looser = reward.replace("< 0.05", "< 0.07").replace("gap < 2 * r_avoid", "gap < r_avoid")
    verdict = judge.judge_sources(policy, looser, "batched")
    assert verdict.passed, verdict.reasons
    assert verdict.constants == {"collision_distance": pytest.approx(0.1), "interior_tolerance": 0.07}


def test_broken_candidates_are_verdicts_not_crashes(judge, paper):
    policy, _ = paper
    verdict = judge.judge_sources(policy, "def compute_reward():\n    return np.ones((1, 1))\n", "batched")
    assert not verdict.passed and "shape" in verdict.reasons[0]
    assert not judge.judge_sources(None, paper[1], "batched").passed
    assert "does not compile" in judge.judge_sources(policy, "def compute_reward(:\n", "batched").reasons[0]


def test_flips_change_exactly_one_sub_goal(judge):
    r = judge.natural.r_avoid
    env, robot = (int(x[0]) for x in np.nonzero(judge.ref_natural))
    base = recenter_cells(judge.natural.select([env]), robot)
    rng = np.random.default_rng(0)

    def goals(s):
        return (
            bool(s.in_region[0, robot]),
            bool(reference_logic(s, 2 * r, np.inf)[0, robot] or not s.in_region[0, robot]),
            bool(reference_logic(s, 0.0, 0.05)[0, robot] or not s.in_region[0, robot]),
        )

    assert goals(base) == (True, True, True)
    assert goals(flip_region(base, robot, rng))[0] is False
    assert goals(flip_collision(base, robot, rng)) == (True, False, True)
    assert goals(flip_interior(base, robot, rng)) == (True, True, False)


def test_reference_logic_is_the_paper_bundle(judge):
    assert np.array_equal(reference_logic(judge.natural, 2 * judge.natural.r_avoid, 0.05), judge.ref_natural)


def test_statistics():
    a = np.array([1, 1, 0, 0, 1, 0])
    assert cohen_kappa(a, a) == 1.0 and cohen_kappa(a, 1 - a) == -1.0
    assert cohen_kappa(np.zeros(4), np.zeros(4)) == 1.0 and cohen_kappa(np.zeros(4), np.array([0, 0, 0, 1])) == 0.0
    force = np.zeros((2, 3, 2))
    force[0, 0] = [1.0, 0.1]
    assert probe_pass_rate(force, np.array([[1.0, 0.0], [1.0, 0.0]])) == 0.5  # zero force never passes
