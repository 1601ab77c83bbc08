"""Ensembles: turn the committee of predictions for one step into one action.

The committee is an array ``[n, d]`` (``d`` = 7 for Bridge actions), OLDEST chunk first; the
last row is the newest chunk's prediction, the reference ``r``. Every rule here is stateless
and is a convex combination of committee rows: :meth:`Ensemble.weights` returns the weights
and :meth:`Ensemble.combine` returns ``weights @ committee``. Definitions follow
docs/vote-method.md ('Ensemble voting', 'Baseline ensembles') exactly:

- ``vote`` (VOTE): cosine of every prediction with r (``a.r / (|a||r| + 1e-7)``, over chosen
  dims), M = {s > tau}, N = the rest; output the uniform mean of M or N.
  ``tie="upstream"`` (default, as the published code): M wins if ``|M| >= floor(n/2)``;
  ``tie="paper"`` (strict rule of the paper): M wins if ``|M| > |N|``.
- ``none``: r.
- ``average``: uniform mean.
- ``temporal`` (ACT): ``w_i = exp(-m i)``, i = 0 the oldest, normalized.
- ``adaptive`` (CogACT): ``w_j = exp(alpha cos(a_j, r))``, normalized.
- ``blend`` (after LeRobot async): ``value = (1 - w_new) value + w_new a`` folded over the
  committee in its order, i.e. by chunk start step (ties: arrival order), oldest first, so
  the newest chunk's prediction is folded in last. LeRobot folds each chunk in when it
  ARRIVES; the two orders differ only when a chunk from a later observation arrives before
  one from an earlier observation.

- ``fresh`` (ours, not in the paper): VOTE's vote over the whole committee; when the
  disagreeing set wins (the newest is the outlier) its mean, as VOTE; when the agreeing set
  wins, the mean over its FRESH members only (at most ``window`` steps older than the newest,
  by their age: the step's index in its chunk). Why: predictions made several steps back
  carry an older plan's smaller, later-in-chunk deltas, and averaging them in slows the arm
  when nothing needs rejecting. The gripper takes the motion's weights (``voted``), the
  newest's value or a majority. Without ages (``ages=None``) every row counts as fresh.

With one prediction every rule returns it. Zero vectors never produce NaN (guarded cosine).
The gripper dimension is combined like the others (by default in ``fresh`` too); binarization
happens downstream (EE stage). ``ages [n]`` (steps since each
prediction's observation, i.e. its index in its chunk) reach :meth:`Ensemble.combine`; only
``fresh`` reads them.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Callable, Sequence
from typing import Annotated, Any, Literal, Protocol, runtime_checkable

import numpy as np
from pydantic import Field

from vote_ctrl.schema import Unique, section

EnsembleKind = Literal["vote", "none", "temporal", "adaptive", "average", "blend", "fresh"]
"""The combination rules, by name (``[ensemble] kind``)."""

COSINE_EPS = 1e-7
"""Guard of the cosine similarity's denominator (upstream value)."""

TieRule = Literal["upstream", "paper"]


@runtime_checkable
class Ensemble(Protocol):
    """Stateless combination rule (docs/design.md, 'Policies and ensembles')."""

    name: str

    def weights(self, committee: np.ndarray) -> np.ndarray:
        """Non-negative weights ``[n]`` summing to 1 over the committee rows."""
        ...

    def combine(self, committee: np.ndarray, ages: np.ndarray | None = None) -> np.ndarray:
        """One action ``[d]`` from ``committee [n, d]`` (oldest first; ``ages [n]`` steps since
        each prediction's observation, None when unknown)."""
        ...


def _check(committee: np.ndarray) -> np.ndarray:
    c = np.asarray(committee, dtype=np.float64)
    if c.ndim != 2 or c.shape[0] < 1:
        raise ValueError(f"committee must be [n >= 1, d], got shape {list(c.shape)}")
    return c


def cosine_to_reference(committee: np.ndarray, dims: np.ndarray | None = None) -> np.ndarray:
    """``s_j = a_j . r / (|a_j| |r| + 1e-7)`` with r the last row, over ``dims`` (all if None)."""
    c = committee if dims is None else committee[:, dims]
    r = c[-1]
    norms = np.sqrt(np.einsum("ij,ij->i", c, c))
    return (c @ r) / (norms * norms[-1] + COSINE_EPS)


class _Base:
    name = "base"

    def weights(self, committee: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def combine(self, committee: np.ndarray, ages: np.ndarray | None = None) -> np.ndarray:
        c = _check(committee)
        if c.shape[0] == 1:
            return c[0].copy()
        return self.weights(c) @ c

    def __repr__(self) -> str:
        params = ", ".join(f"{k}={v!r}" for k, v in vars(self).items() if not k.startswith("_"))
        return f"{type(self).__name__}({params})"


class NoEnsemble(_Base):
    """The newest chunk's action (no ensembling)."""

    name = "none"

    def weights(self, committee: np.ndarray) -> np.ndarray:
        n = _check(committee).shape[0]
        w = np.zeros(n)
        w[-1] = 1.0
        return w


class AverageEnsemble(_Base):
    """Uniform mean of the committee."""

    name = "average"

    def weights(self, committee: np.ndarray) -> np.ndarray:
        n = _check(committee).shape[0]
        return np.full(n, 1.0 / n)


class TemporalEnsemble(_Base):
    """ACT temporal ensembling: ``w_i = exp(-m i)``, i = 0 the OLDEST prediction.

    m = 0.01 (ACT) weighs older predictions slightly more; m < 0 (VOTE's baseline used -0.8)
    weighs newer ones more.
    """

    name = "temporal"

    def __init__(self, m: float = 0.01) -> None:
        if not np.isfinite(m):
            raise ValueError(f"temporal m must be finite, got {m}")
        self.m = float(m)

    def weights(self, committee: np.ndarray) -> np.ndarray:
        n = _check(committee).shape[0]
        i = np.arange(n, dtype=np.float64)
        logits = -self.m * i
        w = np.exp(logits - logits.max())  # shift: no overflow for large |m| n
        return w / w.sum()


class AdaptiveEnsemble(_Base):
    """CogACT adaptive ensemble: ``w_j = exp(alpha cos(a_j, r))``, normalized."""

    name = "adaptive"

    def __init__(self, alpha: float = 0.1, dims: Sequence[int] | None = None) -> None:
        if not np.isfinite(alpha):
            raise ValueError(f"adaptive alpha must be finite, got {alpha}")
        self.alpha = float(alpha)
        self.dims = None if dims is None else np.asarray(dims, dtype=np.intp)

    def weights(self, committee: np.ndarray) -> np.ndarray:
        c = _check(committee)
        logits = self.alpha * cosine_to_reference(c, self.dims)
        w = np.exp(logits - logits.max())
        return w / w.sum()


class BlendEnsemble(_Base):
    """Pairwise blend after LeRobot's async aggregation: ``value = (1 - w_new) value +
    w_new a``, folded over the committee rows in order (by chunk start step, ties in arrival
    order; oldest first). LeRobot folds in ARRIVAL order instead (each chunk as it comes);
    the results differ only when a later observation's chunk arrives first. LeRobot's
    settings: latest_only (w_new = 1), average (0.5), weighted_average (0.7, its default),
    conservative (0.3)."""

    name = "blend"

    def __init__(self, w_new: float = 0.7) -> None:
        if not 0.0 <= w_new <= 1.0:
            raise ValueError(f"blend w_new must be in [0, 1], got {w_new}")
        self.w_new = float(w_new)

    def weights(self, committee: np.ndarray) -> np.ndarray:
        n = _check(committee).shape[0]
        # Fold oldest -> newest: row 0 keeps (1-w)^(n-1), row i >= 1 keeps w (1-w)^(n-1-i).
        keep = 1.0 - self.w_new
        powers = keep ** np.arange(n - 1, -1, -1, dtype=np.float64)
        w = powers.copy()
        w[1:] *= self.w_new
        return w / w.sum()  # sums to 1 already; normalize away rounding


class VoteEnsemble(_Base):
    """VOTE ensemble voting (docs/vote-method.md, 'Ensemble voting').

    Args:
        tau: cosine threshold in [-1, 1]; predictions with ``s > tau`` agree with the newest.
        tie: ``"upstream"`` (default): the agreeing set M wins if ``|M| >= floor(n/2)``, as in
            the published SimplerEnv-Vote code; ``"paper"``: M wins only if ``|M| > |N|``.
        dims: action dims used in the cosine (default all); the mean is over all dims.
    """

    name = "vote"

    def __init__(
        self, tau: float = 0.5, tie: TieRule = "upstream", dims: Sequence[int] | None = None
    ) -> None:
        if not -1.0 <= tau <= 1.0:
            raise ValueError(f"vote tau must be in [-1, 1], got {tau}")
        if tie not in ("upstream", "paper"):
            raise ValueError(f"vote tie rule must be 'upstream' or 'paper', got {tie!r}")
        self.tau = float(tau)
        self.tie: TieRule = tie
        self.dims = None if dims is None else np.asarray(dims, dtype=np.intp)

    def agreeing(self, committee: np.ndarray) -> np.ndarray:
        """Boolean mask of M, the predictions whose cosine with the newest exceeds tau."""
        return cosine_to_reference(_check(committee), self.dims) > self.tau

    def weights(self, committee: np.ndarray) -> np.ndarray:
        c = _check(committee)
        n = c.shape[0]
        if n == 1:
            return np.ones(1)
        in_m = cosine_to_reference(c, self.dims) > self.tau
        m = int(in_m.sum())
        m_wins = m >= n // 2 if self.tie == "upstream" else m > n - m
        chosen = in_m if m_wins else ~in_m
        if not chosen.any():  # cannot happen for n >= 2 under either rule; guard anyway
            chosen = ~chosen
        return chosen / chosen.sum()


GripperRule = Literal["voted", "newest", "majority"]


class FreshVoteEnsemble(_Base):
    """VOTE's vote over the whole committee; the agreeing set's mean over its fresh members.

    The vote is VOTE's (cosine with the newest over ``dims``, threshold ``tau``, the tie
    rule). When the disagreeing set N wins (the newest is the outlier), the output is N's
    mean, as in VOTE: that is where voting rejects a wrong prediction and averages noise. When
    the agreeing set M wins, the mean is over the members of M at most ``window`` steps older
    than the newest (ages: each prediction's index in its chunk): predictions made from a
    state several steps back carry the smaller, later-in-chunk deltas of an older plan, and
    averaging them in slows the arm while nothing needs rejecting.

    Args:
        window: steps of age beyond the newest's that still count as fresh (0: the agreeing
            newest alone).
        tau, tie, dims: VOTE's threshold, tie rule and cosine dims.
        gripper_dim: the gripper's dim (-1: the last, Bridge's 6 and a joint space's n; None:
            none, voted like the others).
        gripper: ``voted`` (the motion's weights: gripper and motion stay in step),
            ``newest`` (the newest prediction's value) or ``majority`` (the newest row of the
            larger side of the weighted rows, open ``>= threshold`` vs closed; ties: newest).
        threshold: the open/closed reading of a gripper value (Bridge: 1 = open).
    """

    name = "fresh"

    def __init__(
        self,
        window: int = 2,
        tau: float = 0.5,
        tie: TieRule = "upstream",
        dims: Sequence[int] | None = None,
        gripper_dim: int | None = -1,
        gripper: GripperRule = "voted",
        threshold: float = 0.5,
    ) -> None:
        if window < 0:
            raise ValueError(f"fresh window must be >= 0 steps, got {window}")
        if gripper not in ("voted", "newest", "majority"):
            raise ValueError(
                f"fresh gripper rule must be 'voted', 'newest' or 'majority', got {gripper!r}"
            )
        self.window = int(window)
        self.gripper: GripperRule = gripper
        self.threshold = float(threshold)
        self.gripper_dim = gripper_dim
        self._vote = VoteEnsemble(tau=tau, tie=tie, dims=dims)

    def fresh(self, n: int, ages: np.ndarray | None) -> np.ndarray:
        """Boolean mask ``[n]`` of the fresh rows (the newest, last, always is)."""
        if ages is None:
            return np.ones(n, dtype=bool)
        a = np.asarray(ages, dtype=np.int64)
        if a.shape != (n,):
            raise ValueError(f"ages must be [{n}], got shape {list(a.shape)}")
        return a <= a[-1] + self.window

    def weights(self, committee: np.ndarray, ages: np.ndarray | None = None) -> np.ndarray:
        """Weights ``[n]`` of the motion dims (the gripper's: :meth:`gripper_weights`)."""
        c = _check(committee)
        n = c.shape[0]
        w = self._vote.weights(c)
        if n == 1 or w[-1] == 0.0:  # one row, or N won: VOTE's output
            return w
        keep = (w > 0) & self.fresh(n, ages)  # M won: its fresh members (the newest is one)
        return keep / keep.sum()

    def gripper_weights(self, committee: np.ndarray, ages: np.ndarray | None = None) -> np.ndarray:
        """Weights ``[n]`` of the gripper dim (one-hot unless ``voted``)."""
        c = _check(committee)
        w = self.weights(c, ages)
        if self.gripper == "voted" or self.gripper_dim is None:
            return w
        out = np.zeros(c.shape[0])
        if self.gripper == "newest":
            out[-1] = 1.0
            return out
        rows = np.flatnonzero(w > 0)
        is_open = c[rows, self.gripper_dim] >= self.threshold
        n_open, n_closed = int(is_open.sum()), int((~is_open).sum())
        if n_open > n_closed:
            side = is_open
        elif n_closed > n_open:
            side = ~is_open
        else:  # a tie: the newest weighted row's reading
            side = is_open == is_open[-1]
        out[rows[side][-1]] = 1.0
        return out

    def combine(self, committee: np.ndarray, ages: np.ndarray | None = None) -> np.ndarray:
        c = _check(committee)
        if c.shape[0] == 1:
            return c[0].copy()
        out = self.weights(c, ages) @ c
        if self.gripper_dim is not None and self.gripper != "voted":
            g = self.gripper_dim
            out[g] = self.gripper_weights(c, ages) @ c[:, g]
        return out


class DisplacementEnsemble:
    """An ensemble over absolute targets (joint positions): the rule sees each prediction's
    displacement from ``origin()``, the current commanded target, and the output is that
    origin plus the rule's combination, the same convex combination of the absolute
    predictions. Why: two nearby absolute joint vectors have a cosine near 1 whatever they
    do, so voting on them would always agree; their displacements from where the arm is
    commanded are what disagree (docs/design.md, 'Policies and ensembles')."""

    def __init__(self, inner: Ensemble, origin: Callable[[], np.ndarray]) -> None:
        self.inner = inner
        self.origin = origin
        self.name = inner.name

    def weights(self, committee: np.ndarray) -> np.ndarray:
        c = _check(committee)
        return self.inner.weights(c - self.origin())

    def combine(self, committee: np.ndarray, ages: np.ndarray | None = None) -> np.ndarray:
        c = _check(committee)
        o = np.asarray(self.origin(), dtype=np.float64)
        return o + self.inner.combine(c - o, ages)

    def __repr__(self) -> str:
        return f"DisplacementEnsemble({self.inner!r})"


ENSEMBLES: dict[str, type[_Base]] = {
    "vote": VoteEnsemble,
    "none": NoEnsemble,
    "temporal": TemporalEnsemble,
    "adaptive": AdaptiveEnsemble,
    "average": AverageEnsemble,
    "blend": BlendEnsemble,
    "fresh": FreshVoteEnsemble,
}
"""The registry: name -> ensemble (``ensemble.kind``, ``--ensemble`` and ``eval --ensembles``
choices are these keys, in this order)."""
if tuple(ENSEMBLES) != typing.get_args(EnsembleKind):  # pragma: no cover - a schema bug
    raise RuntimeError("the ensemble registry and ensemble.kind's choices differ")


def make_ensemble(kind: str, **params: Any) -> Ensemble:
    """Build an ensemble by name, e.g. ``make_ensemble("vote", tau=0.5, tie="upstream")``.

    Parameters: vote(tau, tie, dims), temporal(m), adaptive(alpha, dims), blend(w_new),
    fresh(window, tau, tie, dims, gripper_dim, gripper, threshold); none and average
    take none.
    """
    try:
        cls = ENSEMBLES[kind]
    except KeyError:
        raise ValueError(
            f"unknown ensemble {kind!r}; choose one of {', '.join(ENSEMBLES)}"
        ) from None
    try:
        return cls(**params)
    except TypeError as exc:
        raise ValueError(f"ensemble {kind!r}: {exc}") from None


def ensemble_from_config(cfg: EnsembleConfig) -> Ensemble:
    """Build the ensemble an ``[ensemble]`` section describes."""
    dims = None if list(cfg.dims) == list(range(7)) else list(cfg.dims)
    kind = cfg.kind
    if kind == "vote":
        return make_ensemble("vote", tau=cfg.tau, tie=cfg.tie, dims=dims)
    if kind == "temporal":
        return make_ensemble("temporal", m=cfg.temporal_m)
    if kind == "adaptive":
        return make_ensemble("adaptive", alpha=cfg.adaptive_alpha, dims=dims)
    if kind == "blend":
        return make_ensemble("blend", w_new=cfg.blend_w_new)
    if kind == "fresh":
        return make_ensemble(
            "fresh",
            window=cfg.fresh_window,
            tau=cfg.tau,
            tie=cfg.tie,
            dims=dims,
            gripper=cfg.fresh_gripper,
        )
    return make_ensemble(kind)


@section("ensemble")
class EnsembleConfig:
    """How the committee of predictions for one step becomes one action (docs/vote-method.md,
    'Ensemble voting')."""

    kind: Annotated[
        EnsembleKind,
        Field(description="vote | none | temporal | adaptive | average | blend | fresh"),
    ] = "vote"
    tau: Annotated[
        float, Field(ge=-1.0, le=1.0, description="vote: cosine threshold of the agreeing set")
    ] = 0.5
    tie: Annotated[
        Literal["upstream", "paper"],
        Field(
            description="vote: upstream = M wins if |M| >= floor(n/2); paper = M wins if |M| > |N|"
        ),
    ] = "upstream"
    dims: Annotated[
        list[Annotated[int, Field(ge=0, le=63)]],
        Field(min_length=1, description="action dims used by cosine similarities"),
        Unique,
    ] = dataclasses.field(default_factory=lambda: [0, 1, 2, 3, 4, 5, 6])
    temporal_m: Annotated[
        float, Field(ge=-100.0, le=100.0, description="temporal: w_i = exp(-m i), i = 0 the oldest")
    ] = 0.01
    adaptive_alpha: Annotated[
        float, Field(ge=-100.0, le=100.0, description="adaptive: w_j = exp(alpha cos(a_j, newest))")
    ] = 0.1
    blend_w_new: Annotated[
        float, Field(ge=0.0, le=1.0, description="blend: weight of the newer prediction, pairwise")
    ] = 0.7
    fresh_window: Annotated[
        int,
        Field(
            ge=0,
            le=256,
            description=(
                "fresh: when the agreeing set wins, its members at most this many steps older "
                "than the newest are averaged"
            ),
        ),
    ] = 2
    fresh_gripper: Annotated[
        Literal["voted", "newest", "majority"],
        Field(
            description="fresh: the gripper with the motion's weights, the newest's, or by majority"
        ),
    ] = "voted"
    absolute: Annotated[
        Literal["displacement", "raw"],
        Field(
            description=(
                "absolute action spaces (joints, ee_pose): the rule sees the targets as they "
                "are (raw, measured best on joints) or each one's displacement from the "
                "commanded target (displacement)"
            )
        ),
    ] = "raw"
