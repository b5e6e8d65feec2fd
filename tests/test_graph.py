"""Graph builders and utilities of bms_node.graph."""

from __future__ import annotations

import numpy as np
import pytest

from bms_node import graph as g


def test_builders_return_sorted_normalised_edges() -> None:
    assert g.ring([1, 2, 3, 4]) == [(1, 2), (1, 4), (2, 3), (3, 4)]
    assert g.ring([4, 3, 2, 1]) == [(1, 2), (1, 4), (2, 3), (3, 4)]
    assert g.ring([5, 9]) == [(5, 9)]
    assert g.ring([5]) == []
    assert g.line([3, 1, 2]) == [(1, 2), (1, 3)]
    assert g.star([1, 2, 3]) == [(1, 2), (1, 3)]
    assert g.star([1, 2, 3], center=2) == [(1, 2), (2, 3)]
    assert g.complete([1, 2, 3]) == [(1, 2), (1, 3), (2, 3)]
    with pytest.raises(ValueError):
        g.star([1, 2], center=7)


@pytest.mark.parametrize(
    ("edges", "expected"),
    [
        (g.ring(list(range(1, 5))), 2),
        (g.ring(list(range(1, 13))), 6),
        (g.ring(list(range(1, 8))), 3),
        (g.line(list(range(1, 5))), 3),
        (g.star(list(range(1, 9))), 2),
        (g.complete(list(range(1, 6))), 1),
    ],
)
def test_diameter(edges: list[tuple[int, int]], expected: int) -> None:
    ids = sorted({i for e in edges for i in e})
    assert g.diameter(ids, edges) == expected


def test_disconnected() -> None:
    ids = [1, 2, 3, 4]
    edges = [(1, 2), (3, 4)]
    assert not g.is_connected(ids, edges)
    assert g.reachable(ids, edges, 1) == {1, 2}
    with pytest.raises(ValueError):
        g.diameter(ids, edges)
    assert g.is_connected([7], [])


def test_random_connected_reproducible_and_connected() -> None:
    ids = list(range(1, 21))
    a = g.random_connected(ids, 0.1, seed=42)
    assert a == g.random_connected(ids, 0.1, seed=42)
    assert a != g.random_connected(ids, 0.1, seed=43)
    assert a == sorted(a) and all(x < y for x, y in a)
    for seed in range(30):
        for p in (0.0, 0.2):
            assert g.is_connected(ids, g.random_connected(ids, p, seed))
    assert len(g.random_connected(ids, 0.0, seed=1)) == len(ids) - 1  # a spanning tree
    assert g.random_connected(ids, 1.0, seed=1) == g.complete(ids)
    with pytest.raises(ValueError):
        g.random_connected(ids, 1.5, seed=1)


def test_laplacian_of_ring_has_known_eigenvalues() -> None:
    n = 6
    ids = list(range(10, 10 + n))
    lap = g.laplacian(ids, g.ring(ids))
    assert lap.shape == (n, n)
    assert np.allclose(lap, lap.T)
    assert np.allclose(lap.sum(axis=1), 0.0)
    expected = np.sort(2 - 2 * np.cos(2 * np.pi * np.arange(n) / n))
    assert np.allclose(np.linalg.eigvalsh(lap), expected)
    assert g.lambda_max(ids, g.ring(ids)) == pytest.approx(4.0)


def test_directed_edge_arrays_sum_like_the_laplacian() -> None:
    ids = [3, 7, 9, 12]
    edges = [(3, 7), (3, 12), (7, 9)]
    src, dst = g.directed_edge_arrays(ids, edges)
    assert src.dtype == np.intp and len(src) == 2 * len(edges)
    assert list(zip(src.tolist(), dst.tolist(), strict=True)) == [
        (0, 1),
        (1, 0),
        (0, 3),
        (3, 0),
        (1, 2),
        (2, 1),
    ]
    x = np.array([1.0, 4.0, -2.0, 0.5])
    out = np.zeros(4)
    np.add.at(out, src, x[src] - x[dst])
    assert np.allclose(out, g.laplacian(ids, edges) @ x)


def test_neighbours() -> None:
    nb = g.neighbours([1, 2, 3, 4], g.ring([1, 2, 3, 4]))
    assert nb == {1: [2, 4], 2: [1, 3], 3: [2, 4], 4: [1, 3]}
    assert g.neighbours([1, 2], []) == {1: [], 2: []}
