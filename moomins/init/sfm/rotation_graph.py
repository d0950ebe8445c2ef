"""Absolute rotations of instances from relative ones: a graph, a spanning tree, averaging.

Nodes are instances; an edge (i, j) carries a relative rotation R_ij (camera i's frame →
camera j's, so that the absolute rotations of T_c_o satisfy R_j = R_ij R_i) and a weight (its
inlier count). Per connected group: a maximum-weight spanning tree grown from the
best-connected instance (the largest total weight; its rotation is the identity: the group's
frame is that instance's camera frame) gives the first rotations; where the graph has
cycles, every rotation is then replaced by the weighted chordal mean of what its neighbours
predict (:func:`moomins.init.sfm.unregistered.chordal_mean`), a few sweeps; edges that
disagree with the result by more than ``max_residual_deg`` are dropped and the group is
solved again, so that one wrong relative pose cannot bend a cycle.
"""

from __future__ import annotations

import heapq

import numpy as np

from moomins.geometry import rotation_angle_deg
from moomins.init.sfm.unregistered import chordal_mean

Edges = dict[tuple[int, int], tuple[np.ndarray, float]]


def components(nodes: list[int], edges: Edges) -> list[list[int]]:
    """Connected groups of ``nodes`` (largest first, then by smallest node)."""
    parent = {n: n for n in nodes}

    def root(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for i, j in edges:
        parent[root(i)] = root(j)
    groups: dict[int, list[int]] = {}
    for n in nodes:
        groups.setdefault(root(n), []).append(n)
    return sorted((sorted(g) for g in groups.values()), key=lambda g: (-len(g), g[0]))


def _neighbours(edges: Edges) -> dict[int, list[tuple[int, np.ndarray, float]]]:
    """Per node: (neighbour i, rotation taking camera i's frame to this node's, weight)."""
    out: dict[int, list[tuple[int, np.ndarray, float]]] = {}
    for (i, j), (R, w) in edges.items():
        out.setdefault(j, []).append((i, R, w))
        out.setdefault(i, []).append((j, R.T, w))
    return out


def spanning_tree(group: list[int], edges: Edges) -> tuple[int, dict[int, np.ndarray]]:
    """(root, first rotations) of one connected group along its maximum-weight spanning tree."""
    near = _neighbours(edges)
    root = max(group, key=lambda n: (sum(w for _, _, w in near.get(n, [])), -n))
    R = {root: np.eye(3)}
    heap = [(-w, root, j, n) for n, (j, _, w) in enumerate(near.get(root, []))]
    heapq.heapify(heap)
    while heap:
        _, i, j, n = heapq.heappop(heap)
        if j in R:
            continue
        # near[i][n] is (j, rotation taking camera j's frame to i's): invert it.
        R[j] = near[i][n][1].T @ R[i]
        for m, (k, _, w) in enumerate(near.get(j, [])):
            if k not in R:
                heapq.heappush(heap, (-w, j, k, m))
    return root, R


def refine(R: dict[int, np.ndarray], edges: Edges, root: int, sweeps: int = 10) -> dict[int, np.ndarray]:
    """Weighted chordal averaging over the cycles (the root stays fixed)."""
    near = _neighbours(edges)
    R = dict(R)
    for _ in range(sweeps):
        for j in sorted(R):
            if j == root:
                continue
            predictions = [w * (Rij @ R[i]) for i, Rij, w in near.get(j, []) if i in R]
            if predictions:
                R[j] = chordal_mean(predictions)
    return R


def residuals(R: dict[int, np.ndarray], edges: Edges) -> dict[tuple[int, int], float]:
    """Per edge within R: the angle (degrees) between R_ij and R_j R_i^T."""
    return {(i, j): float(rotation_angle_deg(Rij @ R[i] @ R[j].T))
            for (i, j), (Rij, _) in edges.items() if i in R and j in R}


def average_rotations(edges: Edges, min_group: int = 3, max_residual_deg: float = 10.0,
                      rounds: int = 3) -> list[tuple[int, dict[int, np.ndarray]]]:
    """(root, absolute rotations) per connected group of at least ``min_group`` instances
    (largest first); each group's frame is the camera frame of its root, the best-connected
    instance."""
    edges = dict(edges)
    for _ in range(rounds):
        nodes = sorted({n for e in edges for n in e})
        solved = []
        for group in components(nodes, edges):
            if len(group) < min_group:
                continue
            inner = {e: v for e, v in edges.items() if e[0] in group}
            root, tree = spanning_tree(group, inner)
            solved.append((root, refine(tree, inner, root)))
        bad = [e for _, g in solved for e, r in residuals(g, edges).items() if r > max_residual_deg]
        if not bad:
            return solved
        for e in bad:
            edges.pop(e)
    return solved
