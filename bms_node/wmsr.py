"""The W-MSR-style resilient rule: at each node and tick, ignore the F neighbour values that
deviate most above and the F that deviate most below its own estimate.

Weighted Mean-Subsequence-Reduced (LeBlanc, Zhang, Koutsoukos, Sundaram 2013), applied to the
coupling of the consensus estimators: per node and channel, the neighbours' held values are
compared with the node's own estimate at the start of its step; of those above it, the F
largest are dropped from the coupling sum for this step, likewise the F smallest below it
(fewer when fewer lie on that side). With at most F liars among each node's neighbours
(F-local model) and a (2F + 1)-robust graph, a liar cannot pull a node outside the range of
the honest values. The price: the coupling terms no longer cancel in pairs, so the
dynamic-average estimators lose their exact mean-preservation even without an attacker
(bench/secoc_cost.py measures it). F = 1 needs a 3-robust graph: at least 5 nodes (the
paper's 4-node ring is only 1-robust).
"""

from __future__ import annotations

import numpy as np


def keep_mask(own: np.ndarray, neighbour: np.ndarray, owner: np.ndarray, f: int) -> np.ndarray:
    """(c, m) float mask, 0 on the edges trimmed by the rule, 1 elsewhere.

    own (c, n) each node's estimate at t0; neighbour (c, m) each edge's neighbour value;
    owner (m,) the edge's node. Ties are broken by edge order (ascending neighbour id).
    """
    c, m = neighbour.shape
    keep = np.ones((c, m))
    if f <= 0 or m == 0:
        return keep
    owner = np.asarray(owner)
    for ch in range(c):
        diff = neighbour[ch] - own[ch][owner]
        for node in np.unique(owner):
            edges = np.nonzero(owner == node)[0]
            d = diff[edges]
            above = edges[d > 0][np.argsort(-d[d > 0], kind="stable")][:f]
            below = edges[d < 0][np.argsort(d[d < 0], kind="stable")][:f]
            keep[ch, above] = 0.0
            keep[ch, below] = 0.0
    return keep
