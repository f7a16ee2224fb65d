"""Two-filter smoothing of a track: the EKF run forward and backward in time, fused per epoch.

The RTS smoother (rts.py) reaches back from an epoch only as far as the filter's own segment:
a reacquisition resets the state, and the smoother does not cross it. Where a track runs off
(a corner with one or two usable pairs for a second or two, the error growing along a
direction the pairs do not constrain, then gating the good pairs after it until the snapshot
fixes reset it; docs/results.md, "Tracks"), the states of that run-off stay as the causal
filter left them.

The backward filter is the same EKF over the epochs in reverse order (time t -> t_end - t, a
constant-velocity or -acceleration model is reversible with the velocity's sign flipped). It
comes into the same corner from the other side, with its own segments, resets and gates. Per
epoch k the smoothed state is the fusion (Fraser and Potter 1969) of the forward posterior
(epochs <= k) with the backward prediction (epochs > k, so no measurement counts twice):

    K = P_f (P_f + P_b)^-1,   x = x_f + K (x_b - x_f),   P = K P_b  (= (I - K) P_f)

Over a segment both filters share, with linear measurements, this is the RTS result; across
a run-off each side brings the information the other filter gated away or reset, and the
weights follow each side's covariance, which grows where its pairs stopped constraining it.
Where the backward filter starts a segment at k (no prediction from k + 1), the forward
prediction is fused with the backward posterior instead; where the backward filter has no
state, or neither has a prediction, the forward posterior stands. The forward filter decides
where the track is live, as for the RTS smoother.

The backward filter starts and reacquires from snapshot fixes as the forward one does, and a
fix must hold only measurements the backward filter has not reached yet when it starts from
it, or the fusion counts them twice. The forward filter gets this from causal fixes: a fix is
stamped at its newest measurement, so a track that starts from it has passed the others. The
backward filter gets the mirror (:func:`reversed_snapshots`): each fix stamped at its oldest
measurement, reversed, and made available just after that epoch, so the backward filter
starts at the next epoch (in forward order, the one before the fix's measurements) and its
start carries only measurements later than the epochs it is fused at. Over the fix's own
epochs, the last ones of the log among them, the backward filter has no state and the
forward posterior stands: at the last epoch the smoothed state is the causal one, as it must
be (docs/methods.md, "The backward filter's start").
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import TypeVar

import numpy as np

Epochs = TypeVar("Epochs")


@dataclass(frozen=True)
class Backward:
    """A backward filter's states in forward epoch order, velocity sign restored.

    x, x_pred (T, E, nx); p, p_pred (T, E, nx, nx); live (T, E); boundary (T, E) True where
    the backward prediction into the epoch is not a motion-model step (the backward filter
    started or reacquired there, or padding).
    """

    x: np.ndarray
    p: np.ndarray
    x_pred: np.ndarray
    p_pred: np.ndarray
    live: np.ndarray
    boundary: np.ndarray


def reverse_order(t_s: np.ndarray) -> np.ndarray:
    """Return (T, E) the gather index that reverses each row's leading finite epochs of t_s
    (padding at the end of a row stays in place); it is its own inverse."""
    n = np.isfinite(t_s).sum(axis=1)[:, None]
    j = np.arange(t_s.shape[1])[None]
    return np.where(j < n, n - 1 - j, j)


def _gather(a: np.ndarray, order: np.ndarray) -> np.ndarray:
    return np.take_along_axis(a, order.reshape(order.shape + (1,) * (a.ndim - 2)), axis=1)


def reversed_epochs(epochs: Epochs, t_end_s: float) -> Epochs:
    """Return epochs (a frozen dataclass of (T, E, ...) arrays with a ``t_s`` field: frames,
    logged samples or snapshot fixes) in reverse time order, t -> t_end_s - t."""
    t_s: np.ndarray = epochs.t_s  # type: ignore[attr-defined]
    order = reverse_order(t_s)
    out = {}
    for f in fields(epochs):  # type: ignore[arg-type]
        out[f.name] = _gather(getattr(epochs, f.name), order)
    rt = out["t_s"]
    out["t_s"] = np.where(np.isfinite(rt), t_end_s - rt, np.nan)
    return replace(epochs, **out)  # type: ignore[type-var]


#: A reversed snapshot fix becomes available this long after its oldest measurement's epoch,
#: s: the backward filter starts at the next epoch. Below the 1e-6 s within which the filter
#: matches a fix to the epoch it was made at (its check of a track against the fixes).
AFTER_OWN_EPOCH_S = 1e-7


def reversed_snapshots(snaps: Epochs, t_end_s: float) -> Epochs:
    """Return snapshot fixes (a frozen dataclass with a ``t_s`` (T, F) field, each fix stamped
    at its oldest measurement's time) for the backward filter: in reverse time order, each
    available from just after that measurement's reversed epoch."""
    rev = reversed_epochs(snaps, t_end_s)
    t_s: np.ndarray = rev.t_s  # type: ignore[attr-defined]
    return replace(rev, t_s=t_s + AFTER_OWN_EPOCH_S)  # type: ignore[type-var]


def _flip_velocity(x: np.ndarray, p: np.ndarray, dims: int) -> tuple[np.ndarray, np.ndarray]:
    """Return x, p with the velocity block's sign flipped (reversed time; acceleration keeps)."""
    s = np.ones(x.shape[-1])
    s[dims : 2 * dims] = -1.0
    return x * s, p * s[:, None] * s[None, :]


def backward_in_forward_order(x: np.ndarray, p: np.ndarray, x_pred: np.ndarray,
                              p_pred: np.ndarray, live: np.ndarray, boundary: np.ndarray,
                              t_s: np.ndarray, dims: int) -> Backward:
    """Return the backward filter's outputs (in its own reversed order, arrays as in
    :class:`Backward`) put back into the forward epochs' order ``t_s`` (T, E)."""
    order = reverse_order(t_s)
    xf, pf = _flip_velocity(_gather(x, order), _gather(p, order), dims)
    xp, pp = _flip_velocity(_gather(x_pred, order), _gather(p_pred, order), dims)
    return Backward(xf, pf, xp, pp, _gather(live, order), _gather(boundary, order))


def _fuse(xa: np.ndarray, pa: np.ndarray, xb: np.ndarray, pb: np.ndarray
          ) -> tuple[np.ndarray, np.ndarray]:
    """Return (x (n, nx), p (n, nx, nx)), the fusion of two independent Gaussian estimates."""
    gain_t = np.linalg.solve(pa + pb, pa)  # (P_a + P_b)^-1 P_a = K^T, both symmetric
    k = gain_t.transpose(0, 2, 1)
    x = xa + np.einsum("nij,nj->ni", k, xb - xa)
    p = k @ pb  # not P_a - K P_a, which cancels where P_a is large (a track that just started)
    return x, 0.5 * (p + p.transpose(0, 2, 1))


def two_filter(x_f: np.ndarray, p_f: np.ndarray, x_fp: np.ndarray, p_fp: np.ndarray,
               live_f: np.ndarray, boundary_f: np.ndarray, back: Backward
               ) -> tuple[np.ndarray, np.ndarray]:
    """Return (x (T, E, nx), p (T, E, nx, nx)), the two-filter smoothed track.

    x_f, p_f: the forward filter's posterior at each epoch; x_fp, p_fp its prediction into
    it; live_f (T, E); boundary_f (T, E) True where the forward prediction is not a
    motion-model step; ``back`` the backward filter in forward order.
    """
    x, p = x_f.copy(), p_f.copy()
    both = live_f & back.live & np.isfinite(x_f[..., 0]) & np.isfinite(back.x[..., 0])
    with_bp = both & ~back.boundary & np.isfinite(back.x_pred[..., 0])
    with_fp = both & ~with_bp & ~boundary_f & np.isfinite(x_fp[..., 0])
    if with_bp.any():
        x[with_bp], p[with_bp] = _fuse(x_f[with_bp], p_f[with_bp], back.x_pred[with_bp],
                                       back.p_pred[with_bp])
    if with_fp.any():
        x[with_fp], p[with_fp] = _fuse(x_fp[with_fp], p_fp[with_fp], back.x[with_fp],
                                       back.p[with_fp])
    return x, p


__all__ = ["AFTER_OWN_EPOCH_S", "Backward", "backward_in_forward_order", "reverse_order",
           "reversed_epochs", "reversed_snapshots", "two_filter"]
