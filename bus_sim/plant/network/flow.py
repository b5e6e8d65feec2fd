"""The DC power flow of the network: bus voltages where every bus's power balances.

Buses are the scenario's nodes (index order); a line of loop resistance r joins two of them
with conductance G = 1 / r; a tie (r = 0) makes its two buses one electrical node (a
*group*: buses joined by ties share one voltage, their converters and loads add up). Over the
groups, with L = A^T diag(G) A the conductance Laplacian of the lines that join two groups,
each group g balances

    F_g(V) = sum_{i in g} (P_i(V_g) - P_load,i(V_g)) - V_g (L V)_g = 0          [W]

(the converters' droop and the loads' models: :mod:`.droop`). Summed over the groups,
sum_g V_g (L V)_g = V^T L V = sum over the lines of G (V_a - V_b)^2, the line losses: so at a
solution sum P_i = sum P_load,i + losses exactly, up to the tolerance.

**Newton's method** with the Jacobian

    J = diag(sum_{i in g} (dP_i/dV - dP_load,i/dV) - (L V)_g) - diag(V) L,

a ``scipy.sparse`` matrix factorised by ``scipy.sparse.linalg.splu``. The factorisation is
kept across iterations and across calls (sub-steps) while it still contracts (a chord step:
the residual falls at least tenfold per iteration) and the same converters are at their
bounds; otherwise it is refactorised at the current voltages. A fresh Newton step that does
not lower the residual is halved until it does. Converged when max_g |F_g| is at most
``REL_TOL`` x the power in play (sum |P0| + sum |P*| + 1 W), or a rounding floor of the
conductances (64 eps x V_nom^2 x the largest sum of G at a group) when that is larger.

A *dark* group is held at 0 V (its row of F is V_g itself): its connected part of the network
has no converter that can deliver (every node in it lost, or every converter at its upper
bound 0: the a2 cut-off) and no load that feeds the network (a negative one). Nothing else
supplies it, so its loads, resistances below ``v_load_min``, go dark with it.

Where a solve from the last voltages fails (a singular Jacobian: the converters of a part at
their bounds with constant-power loads make F flat in the part's common voltage; or no
convergence) it starts again from just below ``v_load_min``, where the loads are
resistances and a collapsed network has its solution, the factorisation then shifted off
singularity if need be. Solves that still miss the tolerance are counted.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import splu

from bus_sim.plant.network.droop import LoadLaw, converter

#: The residual's tolerance relative to the power in play (the balance check is 1e-6).
REL_TOL = 1e-10
#: Newton iterations per solve before it gives up (counted, the best voltages kept).
MAX_IT = 60
#: A chord step that lowers the residual by less than this factor asks for a new Jacobian.
CONTRACT = 0.1


@dataclass
class FlowResult:
    """One solve: bus voltages ``v_bus`` (V), converter outputs ``p_out`` and loads
    ``p_load`` per bus (W), ``p_loss`` per line (W, file order; 0 for a tie), the group
    voltages ``v`` (the next solve's start), the iterations and factorisations it took, the
    final max |F| (W) and whether it met the tolerance."""

    v_bus: np.ndarray
    p_out: np.ndarray
    p_load: np.ndarray
    p_loss: np.ndarray
    v: np.ndarray
    iterations: int
    factorisations: int
    residual_w: float
    converged: bool


def _groups(n: int, ties: Sequence[tuple[int, int]]) -> np.ndarray:
    """Group index of each bus: buses joined by ties are one group (union-find)."""
    parent = list(range(n))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a, b in ties:
        ra, rb = root(a), root(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    roots = [root(i) for i in range(n)]
    index = {r: k for k, r in enumerate(dict.fromkeys(roots))}
    return np.array([index[r] for r in roots], dtype=np.intp)


class PowerFlow:
    """The network of ``n`` buses and ``lines`` ((bus index a, bus index b, r_ohm)) at
    nominal voltage ``v_nom`` (V); see the module docstring."""

    def __init__(self, n: int, lines: Sequence[tuple[int, int, float]], v_nom: float) -> None:
        self.n = n
        self.v_nom = float(v_nom)
        self.group = _groups(n, [(a, b) for a, b, r in lines if r == 0.0])
        self.n_g = int(self.group.max()) + 1 if n else 0
        self.tied = self.n_g != n
        ga = np.array([self.group[a] for a, _, _ in lines], dtype=np.intp)
        gb = np.array([self.group[b] for _, b, _ in lines], dtype=np.intp)
        r = np.array([r for _, _, r in lines], dtype=float)
        joins = (r > 0) & (ga != gb)  # a line inside a group carries nothing
        self.line_a, self.line_b = ga, gb
        self.line_g = np.where(joins, 1.0 / np.where(r > 0, r, 1.0), 0.0)  # S, per line
        a, b, g = ga[joins], gb[joins], self.line_g[joins]
        m = self.n_g
        adj = sp.coo_matrix((np.r_[g, g], (np.r_[a, b], np.r_[b, a])), shape=(m, m)).tocsr()
        degree = np.asarray(adj.sum(axis=1)).ravel()
        self.laplacian = (sp.diags(degree) - adj).tocsr()
        every = sp.coo_matrix(
            (np.ones(2 * len(lines)), (np.r_[ga, gb], np.r_[gb, ga])), shape=(m, m)
        )
        self.n_parts, self.part = connected_components(every, directed=False)
        self.floor_w = 64.0 * np.finfo(float).eps * self.v_nom**2 * float(degree.max(initial=0))
        self._lu: Any = None
        self._lu_key: bytes = b""

    # ------------------------------------------------------------------ sums over groups
    def _sum(self, per_bus: np.ndarray) -> np.ndarray:
        if not self.tied:
            return per_bus
        return np.bincount(self.group, weights=per_bus, minlength=self.n_g)

    def dark_groups(self, source: np.ndarray) -> np.ndarray:
        """Groups whose connected part has no bus in ``source`` (per bus: a converter that can
        deliver, or a load that feeds): held at 0 V."""
        if self.n_parts == 1:
            return np.full(self.n_g, not source.any())
        fed = np.bincount(self.part[self.group], weights=source.astype(float),
                          minlength=self.n_parts)  # fmt: skip
        return fed[self.part] == 0.0

    # ------------------------------------------------------------------ the solve
    def solve(
        self,
        p_ref: np.ndarray,
        inv_m: np.ndarray,
        lo: np.ndarray,
        hi: np.ndarray,
        p0: np.ndarray,
        law: LoadLaw,
        v0: np.ndarray,
        commit: bool = True,
    ) -> FlowResult:
        """The flow for converters of reference ``p_ref``, droop ``inv_m``, bounds
        ``lo``/``hi`` and loads ``p0`` (per bus, W, W/V), starting from the group voltages
        ``v0``; ``commit``: keep the factorisation for the next call (False: this call
        changes nothing here)."""
        dark = self.dark_groups((hi > 0.0) | (p0 < 0.0))
        args = (p_ref, inv_m, lo, hi, p0, law, dark)
        res = self._newton(*args, v0, commit)
        if not res.converged:  # again from the loads' resistance region (module docstring)
            low = np.minimum(v0, 0.99 * law.v_low)
            again = self._newton(*args, low, commit)
            again.iterations += res.iterations
            again.factorisations += res.factorisations
            if again.converged or again.residual_w < res.residual_w:
                res = again
        return res

    def _factor(self, v: np.ndarray, diag: np.ndarray, live: np.ndarray, shift: bool) -> Any:
        w = np.where(live, v, 0.0)
        d = np.where(live, diag, 1.0)
        jac = sp.diags(d) - sp.diags(w) @ self.laplacian
        if shift:  # off singularity: J - delta I, delta small against J's diagonal
            size = float(
                np.abs(d).max() + np.abs(w).max() * np.abs(self.laplacian.diagonal()).max()
            )
            jac = jac - sp.identity(self.n_g) * (1e-9 * size + 1e-300)
        return splu(jac.tocsc())

    def _newton(
        self,
        p_ref: np.ndarray,
        inv_m: np.ndarray,
        lo: np.ndarray,
        hi: np.ndarray,
        p0: np.ndarray,
        law: LoadLaw,
        dark: np.ndarray,
        v0: np.ndarray,
        commit: bool,
    ) -> FlowResult:
        group, lap, v_nom = self.group, self.laplacian, self.v_nom
        live = ~dark
        any_dark = bool(dark.any())

        def residual(v: np.ndarray):
            vb = v[group] if self.tied else v
            p, dp, sat = converter(vb, p_ref, inv_m, lo, hi, v_nom)
            pl, dpl = law(p0, vb)
            i_net = lap @ v
            f = self._sum(p - pl) - v * i_net
            if any_dark:
                f = np.where(dark, v, f)
            return f, self._sum(dp - dpl) - i_net, sat, (p, pl)

        scale = float(np.abs(p0).sum() + np.abs(p_ref).sum()) + 1.0
        tol = max(REL_TOL * scale, self.floor_w)
        v = np.where(dark, 0.0, v0)
        f, diag, sat, last = residual(v)
        norm = float(np.abs(f).max()) if f.size else 0.0
        key = sat.tobytes() + dark.tobytes()
        lu: Callable[[np.ndarray], np.ndarray] | None = None
        if self._lu is not None and self._lu_key == key:
            lu = self._lu.solve
        its = factors = 0
        fresh = False
        while norm > tol and its < MAX_IT:
            if lu is None:
                try:
                    fact = self._factor(v, diag, live, shift=False)
                except RuntimeError:  # exactly singular (module docstring)
                    fact = self._factor(v, diag, live, shift=True)
                lu, fresh, factors = fact.solve, True, factors + 1
                key = sat.tobytes() + dark.tobytes()
                if commit:
                    self._lu, self._lu_key = fact, key
            dv = lu(-f)
            its += 1
            vn = v + dv
            fn, dn, sn, ln = residual(vn)
            nn = float(np.abs(fn).max())
            if not nn < norm:
                if not fresh:
                    lu = None  # a stale factorisation: a new one at v
                    continue
                s = 1.0
                while not nn < norm and s > 1e-3:
                    s *= 0.5
                    vn = v + s * dv
                    fn, dn, sn, ln = residual(vn)
                    nn = float(np.abs(fn).max())
                if not nn < norm:
                    break  # no descent along Newton's direction: the best v is kept
            if (nn > CONTRACT * norm and not fresh) or not np.array_equal(sn, sat):
                lu = None
            fresh = False
            v, f, diag, sat, norm, last = vn, fn, dn, sn, nn, ln
        vb = v[group] if self.tied else v
        p, pl = last
        drop = v[self.line_a] - v[self.line_b]
        return FlowResult(
            v_bus=vb, p_out=p, p_load=pl, p_loss=self.line_g * drop * drop, v=v,
            iterations=its, factorisations=factors, residual_w=norm, converged=norm <= tol,
        )  # fmt: skip
