"""One linear program re-solved many times, as branch and cut does: rows are added (cuts) and
column bounds change (branching, fixing) between solves.

With SciPy's bundled HiGHS bindings (``scipy.optimize._highspy._core``, SciPy >= 1.15) the model
stays in one HiGHS instance and each solve starts the dual simplex from the previous basis, a
few pivots instead of a solve from scratch. That module is private, hence the guard: without it
every solve goes through :func:`scipy.optimize.linprog`, the same numbers, several times slower.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse

__all__ = ["highs_core", "RowLP", "solve_binary_program"]


def highs_core():
    """SciPy's HiGHS bindings module, or None where this SciPy lacks them."""
    try:
        from scipy.optimize._highspy import _core

        _core._Highs  # noqa: B018 - the class used here
        return _core
    except (ImportError, AttributeError):
        return None


class RowLP:
    """``min c·x`` subject to ``row_lo <= A x <= row_hi``, ``lo <= x <= hi``.

    Parameters
    ----------
    cost : (n_cols,) array
    a : sparse matrix (n_rows, n_cols)
    row_lo, row_hi : (n_rows,) arrays (``±inf`` for one-sided rows)
    warm : bool
        Use the warm-started HiGHS instance when available (False: always linprog).
    """

    def __init__(self, cost, a, row_lo, row_hi, warm: bool = True):
        self.cost = np.ascontiguousarray(cost, dtype=np.float64)
        self.n_cols = len(self.cost)
        self.core = highs_core() if warm else None
        self._a = [sparse.csr_matrix(a)]
        self._lo = [np.asarray(row_lo, dtype=np.float64)]
        self._hi = [np.asarray(row_hi, dtype=np.float64)]
        self.n_rows = self._a[0].shape[0]
        self.cols = np.arange(self.n_cols, dtype=np.int32)
        if self.core is not None:
            core = self.core
            h = core._Highs()
            h.setOptionValue("output_flag", False)
            h.setOptionValue("presolve", "off")  # keeps the basis between solves
            lp = core.HighsLp()
            lp.num_col_, lp.num_row_ = self.n_cols, self.n_rows
            lp.col_cost_ = self.cost
            lp.col_lower_, lp.col_upper_ = np.zeros(self.n_cols), np.ones(self.n_cols)
            lp.row_lower_ = self._finite(self._lo[0])
            lp.row_upper_ = self._finite(self._hi[0])
            csc = self._a[0].tocsc()
            lp.a_matrix_.format_ = core.MatrixFormat.kColwise
            lp.a_matrix_.start_ = csc.indptr.astype(np.int32)
            lp.a_matrix_.index_ = csc.indices.astype(np.int32)
            lp.a_matrix_.value_ = csc.data.astype(np.float64)
            if h.passModel(lp) != core.HighsStatus.kOk:
                raise RuntimeError("LP: HiGHS rejected the model")
            self.h = h

    def _finite(self, v):
        v = np.array(v, dtype=np.float64)
        v[v == np.inf], v[v == -np.inf] = self.core.kHighsInf, -self.core.kHighsInf
        return v

    @property
    def warm(self) -> bool:
        return self.core is not None

    def add_rows(self, a, row_lo, row_hi) -> None:
        a = sparse.csr_matrix(a)
        if a.shape[0] == 0:
            return
        lo, hi = np.asarray(row_lo, dtype=np.float64), np.asarray(row_hi, dtype=np.float64)
        self._a.append(a)
        self._lo.append(lo)
        self._hi.append(hi)
        self.n_rows += a.shape[0]
        if self.core is not None:
            self.h.addRows(a.shape[0], self._finite(lo), self._finite(hi), int(a.nnz), a.indptr[:-1].astype(np.int32),
                           a.indices.astype(np.int32), a.data.astype(np.float64))

    def rows(self):
        """All rows so far: ``(A as CSR, row_lo, row_hi)``."""
        if len(self._a) > 1:
            self._a = [sparse.vstack(self._a).tocsr()]
            self._lo, self._hi = [np.concatenate(self._lo)], [np.concatenate(self._hi)]
        return self._a[0], self._lo[0], self._hi[0]

    def solve(self, lo=None, hi=None):
        """Returns ``(status, x, objective, row_duals, reduced_costs)``; status 0 optimal,
        2 infeasible (then the rest is None / inf)."""
        lo = np.zeros(self.n_cols) if lo is None else np.asarray(lo, dtype=np.float64)
        hi = np.ones(self.n_cols) if hi is None else np.asarray(hi, dtype=np.float64)
        if self.core is None:
            return self._solve_linprog(lo, hi)
        core, h = self.core, self.h
        h.changeColsBounds(self.n_cols, self.cols, lo, hi)
        h.run()
        status = h.getModelStatus()
        if status not in (core.HighsModelStatus.kOptimal, core.HighsModelStatus.kInfeasible):
            h.clearSolver()  # numerical trouble from the old basis: once more from scratch
            h.run()
            status = h.getModelStatus()
        if status == core.HighsModelStatus.kInfeasible:
            return 2, None, np.inf, None, None
        if status != core.HighsModelStatus.kOptimal:
            raise RuntimeError(f"LP: solve failed ({h.modelStatusToString(status)})")
        sol = h.getSolution()
        x = np.asarray(sol.col_value)
        return 0, x, float(self.cost @ x), np.asarray(sol.row_dual), np.asarray(sol.col_dual)

    def _solve_linprog(self, lo, hi):
        from scipy.optimize import linprog

        a, rlo, rhi = self.rows()
        eq = rlo == rhi
        up, dn = ~eq & np.isfinite(rhi), ~eq & np.isfinite(rlo)
        kw = dict(c=self.cost, bounds=np.column_stack([lo, hi]), method="highs-ds")
        if eq.any():
            kw.update(A_eq=a[eq], b_eq=rlo[eq])
        if up.any() or dn.any():
            kw.update(A_ub=sparse.vstack([a[up], -a[dn]]).tocsr(), b_ub=np.concatenate([rhi[up], -rlo[dn]]))
        res = linprog(**kw)
        if res.status == 2:
            return 2, None, np.inf, None, None
        if res.status != 0:
            raise RuntimeError(f"LP: solve failed ({res.message})")
        duals = np.zeros(self.n_rows)
        if eq.any():
            duals[eq] = res.eqlin.marginals
        if up.any() or dn.any():
            m = np.asarray(res.ineqlin.marginals)
            nu = int(up.sum())
            duals[up] += m[:nu]
            duals[dn] -= m[nu:]
        rc = self.cost - a.T @ duals
        return 0, res.x, float(res.fun), duals, rc


def solve_binary_program(cost, a, row_lo, row_hi, cutoff=None, start=None, time_limit=None, rel_gap=1e-9,
                         integer=None, upper=None):
    """``min c·x`` over binary ``x`` with ``row_lo <= A x <= row_hi`` (HiGHS branch and cut).

    Parameters
    ----------
    cutoff : float, optional
        Only solutions cheaper than this count (HiGHS's ``objective_bound``): "infeasible" then
        means no solution costs less than ``cutoff``, up to HiGHS's tolerances.
    start : (n_cols,) array, optional
        A feasible 0/1 point to start from (its cost prunes the search at once).
    time_limit : float, optional
    integer : (n_cols,) bool array, optional
        Which columns are integer (default: all); the others are continuous.
    upper : (n_cols,) array, optional
        Column upper bounds (default 1: binary integer columns).

    Returns
    -------
    (status, x, objective, dual_bound)
        status ``"optimal"``, ``"infeasible"`` (nothing below ``cutoff``) or ``"stopped"`` (time
        limit: ``x`` the best point found or None, ``dual_bound`` the proven bound).
    """
    cost = np.ascontiguousarray(cost, dtype=np.float64)
    n = len(cost)
    upper = np.ones(n) if upper is None else np.asarray(upper, dtype=np.float64)
    integer = np.ones(n, dtype=bool) if integer is None else np.asarray(integer, dtype=bool)
    core = highs_core()
    if core is None:  # scipy's public interface: no cutoff, no start
        from scipy.optimize import Bounds, LinearConstraint, milp

        opts = {"mip_rel_gap": rel_gap}
        if time_limit is not None:
            opts["time_limit"] = max(1e-3, float(time_limit))
        r = milp(cost, constraints=[LinearConstraint(a, row_lo, row_hi)], integrality=integer.astype(int),
                 bounds=Bounds(0.0, upper), options=opts)
        dual = getattr(r, "mip_dual_bound", None)
        dual = -np.inf if dual is None else float(dual)
        if r.status == 0:
            if cutoff is not None and r.fun >= cutoff:
                return "infeasible", None, np.inf, float(r.fun)
            return "optimal", r.x, float(r.fun), float(r.fun)
        if r.status == 2:
            return "infeasible", None, np.inf, np.inf
        return "stopped", r.x, np.inf if r.x is None else float(r.fun), dual
    h = core._Highs()
    h.setOptionValue("output_flag", False)
    h.setOptionValue("mip_rel_gap", float(rel_gap))
    # restarts (re-presolve once many columns are fixed) cost several times the whole solve on
    # the GTSP programs, mostly in the heuristics they repeat
    h.setOptionValue("mip_allow_restart", False)
    # branching from pseudo-costs at once instead of strong branching each variable first:
    # on the GTSP programs strong branching took most of the LP iterations for little gain
    h.setOptionValue("mip_pscost_minreliable", 0)
    if time_limit is not None:
        h.setOptionValue("time_limit", max(1e-3, float(time_limit)))
    if cutoff is not None:
        h.setOptionValue("objective_bound", float(cutoff))
    fin = lambda v: np.clip(v, -core.kHighsInf, core.kHighsInf).astype(np.float64)  # noqa: E731
    lp = core.HighsLp()
    csc = sparse.csc_matrix(a)
    lp.num_col_, lp.num_row_ = n, csc.shape[0]
    lp.col_cost_ = cost
    lp.col_lower_, lp.col_upper_ = np.zeros(n), upper
    lp.row_lower_, lp.row_upper_ = fin(np.asarray(row_lo, dtype=float)), fin(np.asarray(row_hi, dtype=float))
    lp.a_matrix_.format_ = core.MatrixFormat.kColwise
    lp.a_matrix_.start_ = csc.indptr.astype(np.int32)
    lp.a_matrix_.index_ = csc.indices.astype(np.int32)
    lp.a_matrix_.value_ = csc.data.astype(np.float64)
    lp.integrality_ = [core.HighsVarType.kInteger if t else core.HighsVarType.kContinuous for t in integer]
    if h.passModel(lp) != core.HighsStatus.kOk:
        raise RuntimeError("MIP: HiGHS rejected the model")
    if start is not None:
        sol = core.HighsSolution()
        sol.col_value = np.asarray(start, dtype=np.float64)
        h.setSolution(sol)
    h.run()
    status = h.getModelStatus()
    info = h.getInfo()
    ms = core.HighsModelStatus
    has_x = info.primal_solution_status == core.kSolutionStatusFeasible
    x = np.asarray(h.getSolution().col_value) if has_x else None
    obj = float(info.objective_function_value) if has_x else np.inf
    if status == ms.kOptimal and has_x and (cutoff is None or obj < cutoff):
        return "optimal", x, obj, obj
    if status in (ms.kInfeasible, ms.kOptimal):
        return "infeasible", None, np.inf, np.inf if cutoff is None else float(cutoff)
    return "stopped", x, obj, float(info.mip_dual_bound)
