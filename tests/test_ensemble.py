"""Ensembles: hand-computed cases for every rule, tie rules, edge cases, and properties."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from vote_ctrl.ensemble import (
    COSINE_EPS,
    EnsembleConfig,
    cosine_to_reference,
    ensemble_from_config,
    make_ensemble,
)

E = np.eye(7)


def rows(*vs: list[float]) -> np.ndarray:
    return np.array(vs, dtype=float)


# -- vote: hand-computed -------------------------------------------------------------------------


def test_vote_majority_agrees_with_reference() -> None:
    # Three predictions along +x, one along +y (an outlier mode). Newest (last) is +x.
    c = rows(
        [1, 0, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0, 0], [2, 0, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0, 0]
    )
    out = make_ensemble("vote", tau=0.5).combine(c)
    np.testing.assert_allclose(out, [4 / 3, 0, 0, 0, 0, 0, 0])


def test_vote_newest_is_the_outlier() -> None:
    # Newest points along +y; three older ones along +x. M = {newest}, N = 3 older.
    # upstream: |M| = 1 >= floor(4/2) = 2? no -> mean(N); paper: 1 > 3? no -> mean(N).
    c = rows(
        [1, 0, 0, 0, 0, 0, 0], [3, 0, 0, 0, 0, 0, 0], [2, 0, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0, 0]
    )
    for tie in ("upstream", "paper"):
        out = make_ensemble("vote", tau=0.5, tie=tie).combine(c)
        np.testing.assert_allclose(out, [2, 0, 0, 0, 0, 0, 0])


def test_vote_tie_rules_differ_on_two_disagreeing_predictions() -> None:
    # n = 2, cos = 0: M = {newest}, N = {older}.
    c = rows([0, 1, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0, 0])
    up = make_ensemble("vote", tau=0.5, tie="upstream").combine(c)
    paper = make_ensemble("vote", tau=0.5, tie="paper").combine(c)
    np.testing.assert_allclose(up, c[1])  # |M| = 1 >= floor(2/2) = 1 -> mean(M) = newest
    np.testing.assert_allclose(paper, c[0])  # 1 > 1 is false -> mean(N) = the older one


def test_vote_tie_rules_on_an_even_split_of_four() -> None:
    # n = 4: two agree with the newest (incl. itself), two do not. |M| = |N| = 2.
    c = rows(
        [0, 1, 0, 0, 0, 0, 0], [0, 3, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0, 0], [3, 0, 0, 0, 0, 0, 0]
    )
    up = make_ensemble("vote", tie="upstream").combine(c)
    paper = make_ensemble("vote", tie="paper").combine(c)
    np.testing.assert_allclose(up, [2, 0, 0, 0, 0, 0, 0])  # 2 >= 2 -> M
    np.testing.assert_allclose(paper, [0, 2, 0, 0, 0, 0, 0])  # 2 > 2 false -> N


def test_vote_upstream_minority_of_three() -> None:
    # n = 3, M = {newest} only: upstream 1 >= floor(3/2) = 1 -> M (the newest alone).
    c = rows([0, 1, 0, 0, 0, 0, 0], [0, 2, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(make_ensemble("vote").combine(c), c[2])
    np.testing.assert_allclose(
        make_ensemble("vote", tie="paper").combine(c), [0, 1.5, 0, 0, 0, 0, 0]
    )


def test_vote_threshold_is_strict() -> None:
    # cos(a, r) = 0.5 exactly (60 degrees) is NOT > tau = 0.5 (the guard makes it a hair less).
    r = np.array([1, 0, 0, 0, 0, 0, 0.0])
    a = np.array([0.5, math.sqrt(3) / 2, 0, 0, 0, 0, 0])
    c = np.stack([a, a, r])
    e = make_ensemble("vote", tau=0.5, tie="paper")
    assert not e.agreeing(c)[0]
    np.testing.assert_allclose(e.combine(c), a)  # M = {r}, N = {a, a}; 1 > 2 false -> N
    e2 = make_ensemble("vote", tau=0.49, tie="paper")
    np.testing.assert_allclose(e2.combine(c), (2 * a + r) / 3)


def test_vote_gripper_is_averaged_not_binarized() -> None:
    c = rows([0.01, 0, 0, 0, 0, 0, 1], [0.01, 0, 0, 0, 0, 0, 1], [0.012, 0, 0, 0, 0, 0, 0])
    # cos uses all 7 dims: the gripper flip drags the cosine of the older ones to ~0.01.
    out = make_ensemble("vote", tau=0.5).combine(c)
    np.testing.assert_allclose(out, c[2])  # upstream: |M| = 1 >= 1 -> the newest
    # Restricted to translation dims, all three agree: mean over all dims, gripper 2/3.
    out_xyz = make_ensemble("vote", tau=0.5, dims=[0, 1, 2]).combine(c)
    np.testing.assert_allclose(out_xyz, [0.032 / 3, 0, 0, 0, 0, 0, 2 / 3])


def test_vote_single_prediction_returns_it() -> None:
    c = rows([0.3, -0.2, 0, 0, 0, 0, 1])
    for tie in ("upstream", "paper"):
        np.testing.assert_array_equal(make_ensemble("vote", tie=tie).combine(c), c[0])


def test_zero_vectors_never_give_nan() -> None:
    zero = np.zeros((3, 7))
    for kind in ("vote", "adaptive", "average", "temporal", "blend", "none"):
        out = make_ensemble(kind).combine(zero)
        assert np.all(np.isfinite(out)) and np.all(out == 0), kind
    # Zero reference with non-zero history: every cosine is 0 -> M empty -> mean(N) = all.
    c = rows([1, 0, 0, 0, 0, 0, 0], [3, 0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0, 0])
    s = cosine_to_reference(c)
    np.testing.assert_array_equal(s, [0, 0, 0])
    np.testing.assert_allclose(make_ensemble("vote").combine(c), [4 / 3, 0, 0, 0, 0, 0, 0])


def test_cosine_guard_value() -> None:
    c = rows([3, 4, 0, 0, 0, 0, 0], [3, 4, 0, 0, 0, 0, 0])
    s = cosine_to_reference(c)
    np.testing.assert_allclose(s, 25 / (25 + COSINE_EPS), rtol=0, atol=1e-15)


# -- baselines: hand-computed --------------------------------------------------------------------


def test_none_returns_newest() -> None:
    c = rows([1, 2, 3, 4, 5, 6, 0], [7, 6, 5, 4, 3, 2, 1])
    np.testing.assert_array_equal(make_ensemble("none").combine(c), c[-1])


def test_average_is_uniform_mean() -> None:
    c = rows([1, 0, 0, 0, 0, 0, 0], [2, 0, 0, 0, 0, 0, 1], [6, 3, 0, 0, 0, 0, 1])
    np.testing.assert_allclose(make_ensemble("average").combine(c), [3, 1, 0, 0, 0, 0, 2 / 3])


def test_temporal_weights_oldest_index_zero() -> None:
    c = rows([1, 0, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0, 0], [0, 0, 1, 0, 0, 0, 0])
    w = np.exp(-0.01 * np.arange(3))
    w /= w.sum()
    np.testing.assert_allclose(make_ensemble("temporal", m=0.01).combine(c), [*w, 0, 0, 0, 0])
    assert w[0] > w[1] > w[2]  # ACT's m > 0 favours older predictions
    wn = make_ensemble("temporal", m=-0.8).weights(c)
    np.testing.assert_allclose(wn, np.exp(0.8 * np.arange(3)) / np.exp(0.8 * np.arange(3)).sum())
    assert wn[2] > wn[1] > wn[0]


def test_temporal_large_m_does_not_overflow() -> None:
    c = np.tile(E[0], (200, 1))
    out = make_ensemble("temporal", m=-100.0).combine(c)
    np.testing.assert_allclose(out, E[0])


def test_adaptive_weights_by_cosine_to_newest() -> None:
    c = rows([1, 0, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0, 0])
    s1 = 1 / (1 + COSINE_EPS)
    w = np.array([math.exp(0.1 * s1), math.exp(0.0), math.exp(0.1 * s1)])
    w /= w.sum()
    out = make_ensemble("adaptive", alpha=0.1).combine(c)
    np.testing.assert_allclose(out, [w[0] + w[2], w[1], 0, 0, 0, 0, 0])


def test_blend_folds_pairwise_like_lerobot() -> None:
    c = rows([1, 0, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0, 0], [0, 0, 1, 0, 0, 0, 0])
    # ((a0 * 0.3 + a1 * 0.7) * 0.3 + a2 * 0.7)
    np.testing.assert_allclose(
        make_ensemble("blend", w_new=0.7).combine(c), [0.09, 0.21, 0.7, 0, 0, 0, 0]
    )
    np.testing.assert_allclose(make_ensemble("blend", w_new=1.0).combine(c), c[2])
    np.testing.assert_allclose(
        make_ensemble("blend", w_new=0.5).combine(c[:2]), [0.5, 0.5, 0, 0, 0, 0, 0]
    )


def test_factory_rejects_bad_names_and_parameters() -> None:
    with pytest.raises(ValueError, match="unknown ensemble 'voting'"):
        make_ensemble("voting")
    with pytest.raises(ValueError, match="tau must be in"):
        make_ensemble("vote", tau=1.5)
    with pytest.raises(ValueError, match="tie rule"):
        make_ensemble("vote", tie="strict")
    with pytest.raises(ValueError, match="ensemble 'average'"):
        make_ensemble("average", tau=0.5)
    with pytest.raises(ValueError, match="committee must be"):
        make_ensemble("vote").combine(np.zeros((0, 7)))


def test_from_config_builds_each_kind() -> None:
    for kind in ("vote", "none", "temporal", "adaptive", "average", "blend"):
        e = ensemble_from_config(EnsembleConfig(kind=kind))  # type: ignore[arg-type]
        assert e.name == kind
    e = ensemble_from_config(EnsembleConfig(kind="vote", tau=0.2, tie="paper", dims=[0, 1]))
    assert e.tau == 0.2 and e.tie == "paper" and list(e.dims) == [0, 1]  # type: ignore[attr-defined]


# -- properties ----------------------------------------------------------------------------------

ALL_KINDS = [
    ("vote", {"tau": 0.5, "tie": "upstream"}),
    ("vote", {"tau": 0.0, "tie": "paper"}),
    ("vote", {"tau": -0.3, "tie": "upstream", "dims": [0, 1, 2]}),
    ("none", {}),
    ("average", {}),
    ("temporal", {"m": 0.01}),
    ("temporal", {"m": -0.8}),
    ("adaptive", {"alpha": 0.1}),
    ("adaptive", {"alpha": 5.0}),
    ("blend", {"w_new": 0.7}),
    ("blend", {"w_new": 0.3}),
]

finite = st.floats(-1.0, 1.0, allow_nan=False, width=64)
committees = st.integers(1, 9).flatmap(lambda n: arrays(np.float64, (n, 7), elements=finite))


@settings(max_examples=150, deadline=None)
@given(committees)
def test_output_is_a_convex_combination_of_rows(c: np.ndarray) -> None:
    for kind, params in ALL_KINDS:
        e = make_ensemble(kind, **params)
        w = e.weights(c)
        assert w.shape == (c.shape[0],)
        assert np.all(w >= 0) and math.isclose(w.sum(), 1.0, rel_tol=1e-12)
        out = e.combine(c)
        assert np.all(np.isfinite(out))
        np.testing.assert_allclose(out, w @ c, atol=1e-12)
        # Inside the per-dim hull of the committee (independent of the weights).
        assert np.all(out >= c.min(axis=0) - 1e-12) and np.all(out <= c.max(axis=0) + 1e-12)


@settings(max_examples=100, deadline=None)
@given(committees, st.randoms(use_true_random=False))
def test_permutations_of_older_predictions(c: np.ndarray, rnd) -> None:  # type: ignore[no-untyped-def]
    n = c.shape[0]
    older = list(range(n - 1))
    rnd.shuffle(older)
    perm = [*older, n - 1]  # the newest stays last: it is the reference
    for kind in ("vote", "adaptive", "average"):
        e = make_ensemble(kind)
        np.testing.assert_allclose(e.combine(c[perm]), e.combine(c), atol=1e-12)
    full = list(range(n))
    rnd.shuffle(full)
    np.testing.assert_allclose(
        make_ensemble("average").combine(c[full]), make_ensemble("average").combine(c), atol=1e-12
    )
    np.testing.assert_array_equal(make_ensemble("none").combine(c[perm]), c[-1])


def test_order_matters_where_it_should() -> None:
    c = rows([1, 0, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0, 0], [0, 0, 1, 0, 0, 0, 0])
    swapped = c[[1, 0, 2]]
    for kind in ("temporal", "blend"):
        e = make_ensemble(kind)
        assert not np.allclose(e.combine(c), e.combine(swapped)), kind


nonzero_rows = arrays(
    np.float64,
    st.tuples(st.integers(2, 9), st.just(7)),
    elements=st.floats(-1.0, 1.0, allow_nan=False, width=64),
).filter(lambda c: np.all(np.linalg.norm(c, axis=1) > 1e-2))


@settings(max_examples=150, deadline=None)
@given(nonzero_rows, st.floats(0.05, 20.0) | st.floats(-20.0, -0.05))
def test_vote_commutes_with_scaling(c: np.ndarray, scale: float) -> None:
    # Cosine similarity is invariant to a common scale (the 1e-7 guard is negligible for
    # norms >= 1e-2), so the same set wins and the output scales with the committee.
    e = make_ensemble("vote", tau=0.5)
    base_mask = e.agreeing(c)
    s = cosine_to_reference(c)
    if np.any(np.abs(s - 0.5) < 1e-6):  # too close to the threshold to be scale-stable
        return
    if np.any(np.linalg.norm(scale * c, axis=1) < 1e-2):  # the guard's premise, scaled too
        return
    np.testing.assert_array_equal(e.agreeing(scale * c), base_mask)
    np.testing.assert_allclose(e.combine(scale * c), scale * e.combine(c), rtol=1e-9, atol=1e-12)


# -- fresh: VOTE's vote, the agreeing set averaged over its fresh members ------------------------


def _committee(rows: list[list[float]]) -> np.ndarray:
    return np.array(rows, dtype=np.float64)


def test_fresh_averages_only_the_fresh_members_of_a_winning_agreeing_set() -> None:
    e = make_ensemble("fresh", window=1)
    # oldest first, ages 5, 4, 2, 1: all agree with the newest; only the last two are fresh
    c = _committee(
        [
            [0.2, 0, 0, 0, 0, 0, 1],
            [0.3, 0, 0, 0, 0, 0, 1],
            [1, 0, 0, 0, 0, 0, 1],
            [0.8, 0.1, 0, 0, 0, 0, 1],
        ]
    )
    ages = np.array([5, 4, 2, 1])
    assert e.weights(c, ages).tolist() == [0, 0, 0.5, 0.5]
    np.testing.assert_allclose(e.combine(c, ages)[:2], [0.9, 0.05])
    # VOTE itself averages all four: the old, small deltas slow the arm
    assert make_ensemble("vote").combine(c)[0] == pytest.approx(0.575)
    # without ages every row is fresh: exactly VOTE
    np.testing.assert_array_equal(e.weights(c), make_ensemble("vote").weights(c))
    assert make_ensemble("fresh", window=0).weights(c, ages).tolist() == [0, 0, 0, 1]
    with pytest.raises(ValueError, match="ages must be"):
        e.combine(c, np.array([1, 2]))


def test_fresh_rejects_an_outlier_newest_exactly_as_vote() -> None:
    # the newest points back; the three older agree with each other: N wins, its mean, all ages
    c = _committee(
        [
            [1, 0, 0, 0, 0, 0, 1],
            [1, 0.1, 0, 0, 0, 0, 1],
            [0.9, 0, 0, 0, 0, 0, 1],
            [-1, 0, 0, 0, 0, 0, 1],
        ]
    )
    ages = np.array([8, 6, 2, 1])
    e = make_ensemble("fresh", window=1, dims=[0, 1, 2, 3, 4, 5])
    vote = make_ensemble("vote", dims=[0, 1, 2, 3, 4, 5])
    np.testing.assert_array_equal(e.weights(c, ages), vote.weights(c))
    np.testing.assert_allclose(e.combine(c, ages), vote.combine(c))


def test_fresh_gripper_is_voted_with_the_motion_or_decided_apart() -> None:
    c = _committee(
        [[0.01, 0, 0, 0, 0, 0, 1.0], [0.01, 0, 0, 0, 0, 0, 0.0], [0.01, 0, 0, 0, 0, 0, 0.1]]
    )
    ages = np.array([3, 2, 1])
    voted = make_ensemble("fresh", window=4)
    w = voted.weights(c, ages)
    assert voted.combine(c, ages)[6] == pytest.approx(w @ c[:, 6])  # in step with the motion
    assert make_ensemble("fresh", window=4, gripper="newest").combine(c, ages)[6] == 0.1
    maj = make_ensemble("fresh", window=4, gripper="majority")
    assert maj.combine(c, ages)[6] == 0.1  # two say closed: the newest closed row
    c[1, 6] = 0.9
    assert maj.combine(c, ages)[6] == 0.9  # two say open: the newest open row


def test_fresh_is_in_the_registry_and_the_config() -> None:
    e = ensemble_from_config(EnsembleConfig(kind="fresh", fresh_window=3, fresh_gripper="majority"))
    assert e.name == "fresh" and e.window == 3 and e.gripper == "majority"  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match="window must be >= 0"):
        make_ensemble("fresh", window=-1)


@settings(max_examples=150, deadline=None)
@given(committees, st.integers(0, 4), st.data())
def test_fresh_is_convex_per_dim_and_never_averages_stale_agreement(
    c: np.ndarray, window: int, data: st.DataObject
) -> None:
    n = c.shape[0]
    ages = np.array(
        sorted(data.draw(st.lists(st.integers(0, 12), min_size=n, max_size=n)), reverse=True)
    )
    vote_w = make_ensemble("vote").weights(c)
    for gripper in ("voted", "newest", "majority"):
        e = make_ensemble("fresh", window=window, gripper=gripper)
        out = e.combine(c, ages)
        w = e.weights(c, ages)
        assert np.all(w >= 0) and math.isclose(w.sum(), 1.0, rel_tol=1e-12)
        if n > 1 and vote_w[-1] > 0:  # the agreeing set won: nothing stale in the mean
            assert np.all(w[ages > ages[-1] + window] == 0)
        else:  # VOTE's own output
            np.testing.assert_array_equal(w, vote_w)
        assert np.all(out >= c.min(axis=0) - 1e-12) and np.all(out <= c.max(axis=0) + 1e-12)
        if gripper != "voted":
            assert out[6] in c[:, 6]  # the gripper is one prediction's value
