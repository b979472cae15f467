"""The forest's numba kernels: traversal, probabilities and the counterfactual sweep.

No fastmath: the sums must round exactly as numpy's do in scikit-learn. Every kernel
tests a split with :func:`goes_left`, scikit-learn's rule written once; ``LEAF`` is a
compile-time constant to numba.
"""

from __future__ import annotations

import numba
import numpy as np

from analyzer.forest.arrays import LEAF


@numba.njit(cache=True, inline="always")
def goes_left(v: float, t: float, missing_left: int) -> bool:
    """scikit-learn's split (``Tree._apply_dense``): a row goes left iff
    ``float32(x) <= t``, the float32 value promoted to float64; NaN fails both
    comparisons and follows ``missing_go_to_left``."""
    if v <= t:
        return True
    if v > t:
        return False
    return missing_left != 0


@numba.njit(cache=True)
def _leaf(
    left: np.ndarray,
    right: np.ndarray,
    feature: np.ndarray,
    threshold: np.ndarray,
    missing_left: np.ndarray,
    root: int,
    row: np.ndarray,
) -> int:
    """The leaf ``row`` (float32) reaches from ``root``: sklearn's ``_apply_dense`` loop.

    NaN takes :func:`goes_left`'s third branch, which saves an ``isnan`` per node.
    """
    node = root
    while left[node] != LEAF:
        v = np.float64(row[feature[node]])
        node = left[node] if goes_left(v, threshold[node], missing_left[node]) else right[node]
    return node


@numba.njit(cache=True)
def _proba_one(
    left: np.ndarray,
    right: np.ndarray,
    feature: np.ndarray,
    threshold: np.ndarray,
    missing_left: np.ndarray,
    value: np.ndarray,
    roots: np.ndarray,
    row: np.ndarray,
) -> np.ndarray:
    """One row: the leaves' distributions summed in tree order, then divided by n_trees."""
    n_classes = value.shape[1]
    out = np.zeros(n_classes)
    for k in range(roots.shape[0]):
        leaf = _leaf(left, right, feature, threshold, missing_left, roots[k], row)
        for c in range(n_classes):
            out[c] += value[leaf, c]
    for c in range(n_classes):
        out[c] /= roots.shape[0]
    return out


@numba.njit(cache=True)
def _proba_many(
    left: np.ndarray,
    right: np.ndarray,
    feature: np.ndarray,
    threshold: np.ndarray,
    missing_left: np.ndarray,
    value: np.ndarray,
    roots: np.ndarray,
    x: np.ndarray,
) -> np.ndarray:
    """Many rows, trees outermost so each tree stays in cache; every row still sums its
    leaves in tree order, so the result equals ``_proba_one`` bit for bit."""
    n, n_classes = x.shape[0], value.shape[1]
    out = np.zeros((n, n_classes))
    for k in range(roots.shape[0]):
        for i in range(n):
            leaf = _leaf(left, right, feature, threshold, missing_left, roots[k], x[i])
            for c in range(n_classes):
                out[i, c] += value[leaf, c]
    for i in range(n):
        for c in range(n_classes):
            out[i, c] /= roots.shape[0]
    return out


@numba.njit(cache=True)
def _reachable_splits(
    left: np.ndarray,
    right: np.ndarray,
    feature: np.ndarray,
    threshold: np.ndarray,
    missing_left: np.ndarray,
    roots: np.ndarray,
    row: np.ndarray,
    j: int,
) -> np.ndarray:
    """Mask of the nodes splitting on feature ``j`` that ``row`` reaches for some value of it.

    Splits on ``j`` are followed both ways, every other split the way ``row`` goes.
    """
    mask = np.zeros(left.shape[0], dtype=np.bool_)
    stack = np.empty(left.shape[0], dtype=np.int64)  # each node is pushed at most once
    for k in range(roots.shape[0]):
        stack[0] = roots[k]
        top = 1
        while top > 0:
            top -= 1
            node = stack[top]
            if left[node] == LEAF:
                continue
            if feature[node] == j:
                mask[node] = True
                stack[top] = left[node]
                stack[top + 1] = right[node]
                top += 2
                continue
            v = np.float64(row[feature[node]])
            go = goes_left(v, threshold[node], missing_left[node])
            stack[top] = left[node] if go else right[node]
            top += 1
    return mask


_F32_MAX = float(np.finfo(np.float32).max)
"""The ends of every feature's range: the finite float32 values are all a row can hold."""

_SWEEP_ULP = 2.0**-48
"""``2**5`` units of float64 roundoff: the sweep's margin per operation and tree."""


@numba.njit(cache=True)
def _sweep_runs(
    left: np.ndarray,
    right: np.ndarray,
    feature: np.ndarray,
    threshold: np.ndarray,
    missing_left: np.ndarray,
    value: np.ndarray,
    roots: np.ndarray,
    node_slot: np.ndarray,
    slot_last: np.ndarray,
    slot_first: np.ndarray,
    slot_offset: np.ndarray,
    stack_size: int,
    row32: np.ndarray,
    feats: np.ndarray,
) -> tuple[np.ndarray, ...]:
    """The forest along each feature in ``feats``: its runs and their summed distributions.

    A run is a maximal range of feature ``j``'s slots (see ``counterfactuals.SweepIndex``)
    on which every tree reaches the same leaf, the others at ``row32``; runs are numbered
    across the features, ``start[f]`` being feature ``feats[f]``'s first. Returns per run
    its smallest and largest float32 value (``first``, ``last``) and the sum of its
    leaves' distributions (``total``, in no particular order: not bit-exact), per feature
    the run holding ``row32`` (``own``) and a bound on ``total``'s rounding error together
    with the exact sum's and the division's (``tol``).

    Each tree is walked once per feature: at splits on ``j`` both ways, the slot range
    narrowing, at the others the row's way. The walk meets a tree's leaves in slot order
    and their ranges tile the slots, so each leaf enters a difference array at its first
    slot as its distribution minus the previous leaf's.
    """
    n_trees, n_classes, n_feats = roots.shape[0], value.shape[1], feats.shape[0]
    cap = 0
    for f in range(n_feats):
        cap += slot_offset[feats[f] + 1] - slot_offset[feats[f]] + 1
    first = np.empty(cap)
    last = np.empty(cap)
    total = np.empty((cap, n_classes))
    start = np.empty(n_feats + 1, dtype=np.int64)
    own = np.empty(n_feats, dtype=np.int64)
    tol = np.empty(n_feats)
    st_node = np.empty(stack_size, dtype=np.int64)  # a node is pushed at most once per tree
    st_lo = np.empty(stack_size, dtype=np.int64)
    st_hi = np.empty(stack_size, dtype=np.int64)
    acc = np.empty(n_classes)
    n_runs = 0
    for f in range(n_feats):
        j = feats[f]
        base = slot_offset[j]
        top_slot = slot_offset[j + 1] - base  # slots 0 .. top_slot
        diff = np.zeros((top_slot + 1, n_classes))
        edge = np.zeros(top_slot + 1, dtype=np.bool_)
        n_leaves = 0
        for k in range(n_trees):
            prev = -1
            st_node[0] = roots[k]
            st_lo[0] = 0
            st_hi[0] = top_slot
            top = 1
            while top > 0:
                top -= 1
                node, a, b = st_node[top], st_lo[top], st_hi[top]
                while left[node] != LEAF:
                    fj = feature[node]
                    lc, rc = left[node], right[node]
                    if fj == j:
                        r = node_slot[node]  # slots <= r go left
                        if r < a:
                            node = rc
                        elif r >= b:
                            node = lc
                        else:  # both ways: the right part waits, the left goes first
                            st_node[top], st_lo[top], st_hi[top] = rc, r + 1, b
                            top += 1
                            node, b = lc, r
                    else:  # the row's way, as in _leaf
                        v = np.float64(row32[fj])
                        node = lc if goes_left(v, threshold[node], missing_left[node]) else rc
                if prev < 0:
                    for c in range(n_classes):
                        diff[a, c] += value[node, c]
                else:
                    for c in range(n_classes):
                        diff[a, c] += value[node, c] - value[prev, c]
                edge[a] = True
                prev = node
                n_leaves += 1

        # The row's slot: the first whose last value is >= its own.
        x = np.float64(row32[j])
        lo, hi = 0, top_slot
        while lo < hi:
            mid = (lo + hi) // 2
            if slot_last[base + mid] < x:
                lo = mid + 1
            else:
                hi = mid
        own_slot = lo

        start[f] = n_runs
        run = n_runs - 1
        acc[:] = 0.0
        for i in range(top_slot + 1):
            if edge[i]:  # slot 0 always is: every tree has a leaf there
                if i > 0:
                    last[run] = slot_last[base + i - 1]
                run += 1
                first[run] = -_F32_MAX if i == 0 else slot_first[base + i - 1]
                for c in range(n_classes):
                    acc[c] += diff[i, c]
                    total[run, c] = acc[c]
            if i == own_slot:
                own[f] = run
        last[run] = _F32_MAX
        n_runs = run + 1
        # Each operation above (two per leaf, one per run) errs by at most an ulp of
        # n_trees, and so does each of the exact kernel's n_trees additions and its
        # division: 2**5 ulps per operation bound both sums' distance with room to spare.
        tol[f] = _SWEEP_ULP * n_trees * (2 * n_leaves + top_slot + n_trees + 4)
    start[n_feats] = n_runs
    return first[:n_runs], last[:n_runs], total[:n_runs], start, own, tol


@numba.njit(cache=True)
def _may_win(total: np.ndarray, run: int, target: int, tol: float) -> bool:
    """Whether ``target`` can be the exact argmax where the swept sums are ``total[run]``."""
    best_other = -np.inf
    for c in range(total.shape[1]):
        if c != target and total[run, c] > best_other:
            best_other = total[run, c]
    return bool(total[run, target] >= best_other - tol)


@numba.njit(cache=True)
def _stream_head(
    below: bool,
    run: int,
    r0: int,
    r1: int,
    target: int,
    x: float,
    lo: float,
    hi: float,
    tol: float,
    first: np.ndarray,
    last: np.ndarray,
    total: np.ndarray,
    known: np.ndarray,
) -> tuple[int, float]:
    """The next candidate of one feature on one side of the row: the nearest run left.

    Scans runs from ``run`` away from the row (down if ``below``) within ``[r0, r1)``,
    skipping those empty inside ``[lo, hi]`` (float32 ends), those the sweep rules out and
    those already found (``known``) to predict another class. A run's point nearest ``x``
    is its last value cut by ``hi`` below the row, its first cut by ``lo`` above it; that
    point's ``|delta|`` never decreases along the scan. Returns the run (-1 when none is
    left) and the ``|delta|``.
    """
    step = -1 if below else 1
    while r0 <= run < r1:
        if below:
            point = min(last[run], hi)
            if point < lo:
                break  # every run further down is below lo too
            inside = point >= first[run]
        else:
            point = max(first[run], lo)
            if point > hi:
                break
            inside = point <= last[run]
        if (
            inside
            and (known[run] < 0 or known[run] == target)
            and _may_win(total, run, target, tol)
        ):
            return run, abs(point - x)
        run += step
    return -1, 0.0


@numba.njit(cache=True)
def _sweep_counterfactuals(
    left: np.ndarray,
    right: np.ndarray,
    feature: np.ndarray,
    threshold: np.ndarray,
    missing_left: np.ndarray,
    value: np.ndarray,
    roots: np.ndarray,
    node_slot: np.ndarray,
    slot_last: np.ndarray,
    slot_first: np.ndarray,
    slot_offset: np.ndarray,
    stack_size: int,
    row: np.ndarray,
    feats: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    targets: np.ndarray,
) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """The class ``row`` predicts and, per target, where the nearest change to it lies.

    ``row`` is the float64 row (``|delta|`` is measured from it; the trees see its
    float32 cast); ``lo``/``hi`` are the float32 ends of each feature's bound (infinite if
    none). Returns the predicted class (-1 if the cast overflows), and per target the
    position in ``feats`` of the feature to move (-1 when no single-feature change works,
    or the target is the predicted class), its new value, and whether a lower value might
    have the same rounded ``|delta|`` (see ``counterfactuals._lowest_tied``).

    Candidates come, per feature and side of the row, in order of ``|delta|``; the
    streams are merged by ``(|delta|, feature, side)`` and each head is checked with the
    exact kernel (once per run, shared by the targets) until one predicts the target.
    """
    n_classes, n_feats, n_targets = value.shape[1], feats.shape[0], targets.shape[0]
    out_pos = np.full(n_targets, -1, dtype=np.int64)
    out_val = np.zeros(n_targets)
    out_tie = np.zeros(n_targets, dtype=np.bool_)
    row32 = np.empty(row.shape[0], dtype=np.float32)
    for i in range(row.shape[0]):
        row32[i] = np.float32(row[i])
        if np.isinf(row32[i]):
            return -1, out_pos, out_val, out_tie
    p = _proba_one(left, right, feature, threshold, missing_left, value, roots, row32)
    now = 0
    for c in range(1, n_classes):
        if p[c] > p[now]:
            now = c
    first, last, total, start, own, tol = _sweep_runs(
        left,
        right,
        feature,
        threshold,
        missing_left,
        value,
        roots,
        node_slot,
        slot_last,
        slot_first,
        slot_offset,
        stack_size,
        row32,
        feats,
    )
    known = np.full(first.shape[0], -1, dtype=np.int64)  # exact class per run, once checked
    work = row32.copy()
    n_streams = 2 * n_feats  # stream 2f looks below the row along feats[f], 2f + 1 above
    head = np.empty(n_streams, dtype=np.int64)
    dist = np.empty(n_streams)
    for ti in range(n_targets):
        target = targets[ti]
        if target == now:
            continue
        for s in range(n_streams):
            f = s // 2
            below = s % 2 == 0
            from_run = own[f] - 1 if below else own[f] + 1
            head[s], dist[s] = _stream_head(
                below,
                from_run,
                start[f],
                start[f + 1],
                target,
                row[feats[f]],
                lo[f],
                hi[f],
                tol[f],
                first,
                last,
                total,
                known,
            )
        while True:
            best = -1
            for s in range(n_streams):  # ties: the first feature, then below before above
                if head[s] >= 0 and (best < 0 or dist[s] < dist[best]):
                    best = s
            if best < 0:
                break
            f = best // 2
            below = best % 2 == 0
            run = head[best]
            point = min(last[run], hi[f]) if below else max(first[run], lo[f])
            if known[run] < 0:
                j = feats[f]
                work[j] = np.float32(point)
                p = _proba_one(left, right, feature, threshold, missing_left, value, roots, work)
                work[j] = row32[j]
                cls = 0
                for c in range(1, n_classes):
                    if p[c] > p[cls]:
                        cls = c
                known[run] = cls
            if known[run] == target:
                out_pos[ti] = f
                out_val[ti] = point
                # Far from x, |delta| rounds alike for neighbouring values. Above the row
                # the lowest of those is the nearest, found here; below it the reference
                # would take the lowest candidate of all at that |delta|: the caller looks.
                if below:
                    down = np.float64(np.nextafter(np.float32(point), np.float32(-np.inf)))
                    out_tie[ti] = abs(down - row[feats[f]]) == dist[best]
                break
            head[best], dist[best] = _stream_head(
                below,
                run,
                start[f],
                start[f + 1],
                target,
                row[feats[f]],
                lo[f],
                hi[f],
                tol[f],
                first,
                last,
                total,
                known,
            )
    return now, out_pos, out_val, out_tie
