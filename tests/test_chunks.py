"""ChunkHistory: which predictions cover step k; rejection of invalid chunks; staleness."""

from __future__ import annotations

import contextlib
import threading

import numpy as np
import pytest

from vote_ctrl.chunks import ActionChunk, ChunkHistory, ChunkRejected, check_actions


def chunk(
    start: int, n: int = 4, value: float | None = None, t_ready: float = 0.0, cid: int = -1
) -> ActionChunk:
    """Actions whose dim 0 encodes (start, i): start + i / 100 unless ``value`` is given."""
    a = np.zeros((n, 7))
    a[:, 0] = value if value is not None else start + np.arange(n) / 100
    a[:, 6] = 1.0
    return ActionChunk(start, a, t_obs_s=0.0, t_ready_s=t_ready, chunk_id=cid)


def visible_history(**kw) -> ChunkHistory:  # type: ignore[no-untyped-def]
    h = ChunkHistory(7, 16, **kw)
    h.advance(0.0)
    return h


def test_predictions_for_overlapping_chunks_oldest_first() -> None:
    h = visible_history()
    h.add(chunk(0))  # covers 0..3
    h.add(chunk(2))  # covers 2..5
    h.add(chunk(3))  # covers 3..6
    c, src = h.predictions_with_sources(3, max_n=8)
    np.testing.assert_allclose(c[:, 0], [0.03, 2.01, 3.0])
    np.testing.assert_array_equal(src[:, 1], [3, 1, 0])  # index inside each chunk
    assert list(src[:, 0]) == [0, 1, 2]


def test_max_n_keeps_the_newest() -> None:
    h = visible_history()
    for s in range(4):
        h.add(chunk(s, n=8))
    c = h.predictions_for(5, max_n=2)
    np.testing.assert_allclose(c[:, 0], [2 + 0.03, 3 + 0.02])  # chunks starting at 2 and 3


def test_no_prediction_for_past_steps() -> None:
    h = visible_history()
    h.add(chunk(0, n=10))
    assert len(h.predictions_for(5, 8)) == 1
    assert len(h.predictions_for(4, 8)) == 0  # step 4 is past once step 5 was executed
    assert h.stats.past_queries == 1
    assert len(h.predictions_for(5, 8)) == 1  # the current step may be asked again


def test_chunk_arriving_late_drops_its_past_predictions() -> None:
    h = visible_history()
    h.predictions_for(6, 8)  # the loop is at step 6
    h.add(chunk(3, n=6))  # covers 3..8: 3..6 are past (4 predictions), 7..8 usable
    assert h.stats.stale_predictions_dropped == 4
    assert len(h.predictions_for(7, 8)) == 1
    with pytest.raises(ChunkRejected) as exc:
        h.add(chunk(0, n=4))  # covers 0..3: wholly stale
    assert exc.value.reason == "stale"
    assert h.stats.rejected["stale"] == 1
    assert h.stats.stale_predictions_dropped == 8


def test_chunks_become_visible_at_their_ready_time() -> None:
    h = ChunkHistory(7, 16)
    h.add(chunk(0, n=8, t_ready=0.5))
    h.advance(0.49)
    assert len(h.predictions_for(0, 8)) == 0
    assert len(h.pending()) == 1
    assert h.advance(0.5) == 1
    assert len(h.predictions_for(1, 8)) == 1
    assert h.stats.stale_predictions_dropped == 1  # step 0 passed before it was ready


@pytest.mark.parametrize(
    "actions, reason",
    [
        (np.full((4, 7), np.nan), "nonfinite"),
        (np.array([[0, 0, 0, 0, 0, np.inf, 1.0]] * 4), "nonfinite"),
        (np.zeros((4, 6)), "shape"),
        (np.zeros((4, 7, 1)), "shape"),
        (np.zeros((0, 7)), "shape"),
        (np.zeros(7), "shape"),
        ([[0.0] * 7] * 4, "not_array"),
        (np.array([["a"] * 7] * 4), "not_array"),
        (np.full((4, 7), 5.0), "out_of_range"),
    ],
)
def test_invalid_chunks_are_rejected_counted_and_never_stored(actions, reason: str) -> None:  # type: ignore[no-untyped-def]
    h = visible_history(max_abs=[1.0] * 7)
    with pytest.raises(ChunkRejected) as exc:
        h.add(ActionChunk(0, actions, 0.0, 0.0))
    assert exc.value.reason == reason
    assert h.stats.rejected[reason] == 1
    assert h.visible() == [] and h.pending() == []
    assert len(h.predictions_for(0, 8)) == 0


def test_wrong_chunk_size_rejected_when_fixed() -> None:
    h = ChunkHistory(7, 8, chunk_size=8)
    with pytest.raises(ChunkRejected, match="expected 8 actions"):
        h.add(chunk(0, n=4))


def test_stored_actions_are_a_private_read_only_copy() -> None:
    h = visible_history()
    c = chunk(0)
    stored = h.add(c)
    c.actions[:] = 99.0  # the producer reuses its buffer
    assert h.predictions_for(0, 8)[0, 0] == 0.0
    with pytest.raises(ValueError):
        stored.actions[0, 0] = 1.0


def test_capacity_bounds_the_history() -> None:
    h = ChunkHistory(7, 3)
    h.advance(0.0)
    for s in range(5):
        h.add(chunk(0, n=50, value=float(s)))
    assert len(h.visible()) == 3
    np.testing.assert_allclose(h.predictions_for(0, 8)[:, 0], [2, 3, 4])


def test_newest_means_latest_observation_even_if_it_arrives_first() -> None:
    h = visible_history()
    h.add(chunk(5, n=8, value=5.0))
    h.add(chunk(3, n=8, value=3.0))  # older observation, arrived later
    np.testing.assert_allclose(h.predictions_for(6, 8)[:, 0], [3.0, 5.0])
    np.testing.assert_allclose(h.predictions_for(7, 1)[:, 0], [5.0])


def test_check_actions_message_names_position() -> None:
    a = np.zeros((3, 7))
    a[2, 4] = np.nan
    with pytest.raises(ChunkRejected, match="action 2, dim 4"):
        check_actions(a, 7)


def test_concurrent_add_and_query() -> None:
    h = ChunkHistory(7, 64)
    h.advance(0.0)
    stop = threading.Event()
    errors: list[BaseException] = []

    def producer() -> None:
        try:
            s = 0
            while not stop.is_set():
                with contextlib.suppress(ChunkRejected):
                    h.add(chunk(s, n=16, value=1.0))
                s += 1
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    th = threading.Thread(target=producer)
    th.start()
    try:
        for k in range(0, 20000, 7):
            c = h.predictions_for(k, 8)
            assert np.all(c[:, 0] == 1.0)
    finally:
        stop.set()
        th.join()
    assert not errors
