"""Communication graphs of the BESS nodes (numpy only).

A graph is a list of node ids (CANopen node-IDs, in a fixed order) and a list of undirected edges.
Every edge is a tuple ``(a, b)`` of node ids with ``a < b``; builders return the edges sorted and
without duplicates. Where a function returns arrays indexed by node, the index of a node is its
position in ``ids`` (not its id).

Builders take the ids in the order given: ``ring([1, 2, 3, 4])`` links 1-2, 2-3, 3-4, 4-1.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Sequence

import numpy as np

Edge = tuple[int, int]


def _norm(a: int, b: int) -> Edge:
    return (a, b) if a < b else (b, a)


def _finish(edges: Iterable[tuple[int, int]]) -> list[Edge]:
    return sorted({_norm(int(a), int(b)) for a, b in edges if a != b})


def ring(ids: Sequence[int]) -> list[Edge]:
    """Cycle through ``ids`` in order (two nodes: one edge; one node: no edge)."""
    n = len(ids)
    if n < 2:
        return []
    return _finish((ids[i], ids[(i + 1) % n]) for i in range(n))


def line(ids: Sequence[int]) -> list[Edge]:
    """Path through ``ids`` in order."""
    return _finish((ids[i], ids[i + 1]) for i in range(len(ids) - 1))


def star(ids: Sequence[int], center: int | None = None) -> list[Edge]:
    """Every node linked to ``center`` (default: the first id)."""
    if not ids:
        return []
    c = ids[0] if center is None else center
    if c not in ids:
        raise ValueError(f"star center {c} is not one of the nodes")
    return _finish((c, i) for i in ids if i != c)


def complete(ids: Sequence[int]) -> list[Edge]:
    """Every pair of nodes linked."""
    return _finish((ids[i], ids[j]) for i in range(len(ids)) for j in range(i + 1, len(ids)))


def random_connected(ids: Sequence[int], p: float, seed: int) -> list[Edge]:
    """A random connected graph, reproducible from ``seed``.

    A uniformly random spanning tree-like backbone (each node, in a random order, links to a
    random node placed before it) guarantees connectivity; then every other pair is linked with
    probability ``p``. Uses :func:`numpy.random.default_rng`, so the same ids, ``p`` and ``seed``
    give the same edges on every platform.
    """
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"edge probability p = {p} is outside [0, 1]")
    rng = np.random.default_rng(seed)
    n = len(ids)
    order = [ids[int(k)] for k in rng.permutation(n)]
    edges = {_norm(order[k], order[int(rng.integers(0, k))]) for k in range(1, n)}
    for i in range(n):
        for j in range(i + 1, n):
            e = _norm(ids[i], ids[j])
            # draw for every pair, even tree edges, so the stream does not depend on the tree
            if rng.random() < p:
                edges.add(e)
    return sorted(edges)


def neighbours(ids: Sequence[int], edges: Iterable[tuple[int, int]]) -> dict[int, list[int]]:
    """Adjacency: node id -> sorted list of neighbour ids (every id present, maybe empty)."""
    adj: dict[int, set[int]] = {i: set() for i in ids}
    for a, b in edges:
        adj[a].add(b)
        adj[b].add(a)
    return {i: sorted(adj[i]) for i in ids}


def _bfs(adj: dict[int, list[int]], start: int) -> dict[int, int]:
    dist = {start: 0}
    queue = deque([start])
    while queue:
        u = queue.popleft()
        for v in adj[u]:
            if v not in dist:
                dist[v] = dist[u] + 1
                queue.append(v)
    return dist


def reachable(ids: Sequence[int], edges: Iterable[tuple[int, int]], start: int) -> set[int]:
    """Node ids reachable from ``start`` (including it)."""
    return set(_bfs(neighbours(ids, edges), start))


def is_connected(ids: Sequence[int], edges: Iterable[tuple[int, int]]) -> bool:
    """True if every node can reach every other (an empty or one-node graph is connected)."""
    if len(ids) <= 1:
        return True
    return len(reachable(ids, edges, ids[0])) == len(set(ids))


def diameter(ids: Sequence[int], edges: Iterable[tuple[int, int]]) -> int:
    """Longest shortest path, in hops (BFS from every node). Raises ValueError if disconnected."""
    adj = neighbours(ids, edges)
    best = 0
    for i in ids:
        dist = _bfs(adj, i)
        if len(dist) != len(adj):
            raise ValueError("the graph is disconnected: its diameter is infinite")
        best = max(best, max(dist.values()))
    return best


def laplacian(ids: Sequence[int], edges: Iterable[tuple[int, int]]) -> np.ndarray:
    """Graph Laplacian L = D - A (float, shape (n, n), rows in the order of ``ids``)."""
    index = {node: k for k, node in enumerate(ids)}
    n = len(ids)
    lap = np.zeros((n, n))
    for a, b in edges:
        i, j = index[a], index[b]
        lap[i, j] -= 1.0
        lap[j, i] -= 1.0
        lap[i, i] += 1.0
        lap[j, j] += 1.0
    return lap


def lambda_max(ids: Sequence[int], edges: Iterable[tuple[int, int]]) -> float:
    """Largest eigenvalue of the Laplacian (0 for a graph without edges)."""
    if len(ids) == 0:
        return 0.0
    return float(np.linalg.eigvalsh(laplacian(ids, edges))[-1])


def directed_edge_arrays(
    ids: Sequence[int], edges: Iterable[tuple[int, int]]
) -> tuple[np.ndarray, np.ndarray]:
    """Both directions of every edge as index arrays ``(src, dst)`` (dtype intp).

    Index = position in ``ids``. For edge (a, b) both (a -> b) and (b -> a) appear, so for a
    vectorised estimator ``np.add.at(out, src, f(x[src] - x[dst]))`` sums over each node's
    neighbours. Pairs are ordered by edge: edge k gives entries 2k (a->b) and 2k+1 (b->a).
    """
    index = {node: k for k, node in enumerate(ids)}
    src: list[int] = []
    dst: list[int] = []
    for a, b in edges:
        i, j = index[a], index[b]
        src += [i, j]
        dst += [j, i]
    return np.asarray(src, dtype=np.intp), np.asarray(dst, dtype=np.intp)


#: Largest graph whose r-robustness is checked exactly (3^n subset pairs).
ROBUST_EXACT_MAX = 10


def _r_reachable(subset: int, adj_mask: list[int], r: int) -> bool:
    """Some node of ``subset`` (a bit mask) has at least ``r`` neighbours outside it."""
    s = subset
    while s:
        low = s & -s
        i = low.bit_length() - 1
        if bin(adj_mask[i] & ~subset).count("1") >= r:
            return True
        s ^= low
    return False


def is_r_robust(ids: Sequence[int], edges: Iterable[tuple[int, int]], r: int) -> bool:
    """Exact r-robustness (LeBlanc et al. 2013): for every pair of disjoint nonempty node sets
    S1, S2, at least one of them is r-reachable (holds a node with >= r neighbours outside
    its set). Exponential: 3^n pairs; for ``len(ids) <= ROBUST_EXACT_MAX`` only."""
    ids = list(ids)
    n = len(ids)
    if n > ROBUST_EXACT_MAX:
        raise ValueError(f"exact robustness check is for up to {ROBUST_EXACT_MAX} nodes, not {n}")
    pos = {v: i for i, v in enumerate(ids)}
    adj_mask = [0] * n
    for a, b in edges:
        adj_mask[pos[a]] |= 1 << pos[b]
        adj_mask[pos[b]] |= 1 << pos[a]
    reach = [_r_reachable(s, adj_mask, r) for s in range(1 << n)]
    full = (1 << n) - 1
    for s1 in range(1, full + 1):
        if reach[s1]:
            continue
        rest = full & ~s1
        s2 = rest
        while s2:  # every nonempty subset of the rest
            if not reach[s2]:
                return False
            s2 = (s2 - 1) & rest
    return True


def robust_enough(ids: Sequence[int], edges: Iterable[tuple[int, int]], r: int) -> tuple[bool, str]:
    """Whether the graph is r-robust, and how that was decided: exactly up to
    :data:`ROBUST_EXACT_MAX` nodes, above by the sufficient condition min degree >=
    floor(n / 2) + r - 1 (LeBlanc et al. 2013, Lemma 7), which may refuse a robust graph."""
    ids = list(ids)
    edges = list(edges)
    if len(ids) <= ROBUST_EXACT_MAX:
        return is_r_robust(ids, edges, r), "exact check"
    deg = {v: 0 for v in ids}
    for a, b in edges:
        deg[a] += 1
        deg[b] += 1
    need = len(ids) // 2 + r - 1
    return min(deg.values()) >= need, f"sufficient condition min degree >= {need}"
