"""QP back ends of the safety filter (:mod:`vote_ctrl.control.safety`).

Each solves ``min 1/2 x'Hx + f'x`` s.t. ``lo <= [x; G x] <= up`` with a constant diagonal
``H`` and a fixed sparsity pattern of ``G`` (only its Jacobian block changes from tick to
tick), warm-started from the previous solve:

- :class:`OsqpBackend`: OSQP (ADMM) with ``A = [I; G]`` in CSC built once from a fixed mask,
  polishing and printing off;
- :class:`DaqpBackend`: DAQP (dual active set, exact), warm-started from the previous working
  set.

``solve`` returns ``(x, status code)`` with ``x`` None when the solve failed or is not optimal;
the filter counts that and brakes. "No bound" is :data:`INF` (1e30) for both solvers.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import osqp
from scipy import sparse

FloatArray = npt.NDArray[np.float64]
INF = 1e30
"""'No bound' for both solvers (OSQP_INFTY and DAQP's infinity are 1e30)."""


class QPBackend:
    """Solves ``min 1/2 x'Hx + f'x`` s.t. ``lo <= [x; G x] <= up`` with a constant diagonal H
    and a fixed pattern of G (only its Jacobian block changes)."""

    name: str

    def solve(
        self, f: FloatArray, lo: FloatArray, up: FloatArray, g: FloatArray
    ) -> tuple[FloatArray | None, int]:
        """Returns (x, status code); x is None when the solve failed or is not optimal."""
        raise NotImplementedError


class DaqpBackend(QPBackend):
    """DAQP (dual active set, exact), warm-started from the previous working set."""

    name = "daqp"

    def __init__(
        self,
        h_diag: FloatArray,
        f: FloatArray,
        lo: FloatArray,
        up: FloatArray,
        g: FloatArray,
        iter_limit: int,
    ) -> None:
        try:
            import daqp
        except ImportError as exc:  # pragma: no cover - daqp ships with mink
            raise ImportError(
                "safety filter backend 'daqp' needs the daqp package (pip install daqp); "
                "or use backend='osqp'"
            ) from exc
        self._model = daqp.Model()
        flag, _ = self._model.setup(np.diag(h_diag), f, g, up, lo)
        if flag < 0:
            raise RuntimeError(f"daqp setup of the safety-filter QP failed (exitflag {flag})")
        self._model.settings = {"iter_limit": iter_limit}

    def solve(
        self, f: FloatArray, lo: FloatArray, up: FloatArray, g: FloatArray
    ) -> tuple[FloatArray | None, int]:
        model = self._model
        flag = model.update(f=f, A=g, bupper=up, blower=lo)
        if flag < 0:
            return None, int(flag)
        x, _, exitflag, _ = model.solve()
        if exitflag != 1:  # 1 = optimal (2 would mean DAQP-native soft rows: none here)
            return None, int(exitflag)
        return x, 1


class OsqpBackend(QPBackend):
    """OSQP with ``A = [I; G]`` in CSC built from a fixed mask: the Jacobian block is always
    structurally present (never built from a dense matrix, whose zeros would be dropped and
    break ``update(Ax=)`` the day an entry passes through 0)."""

    name = "osqp"

    def __init__(
        self,
        h_diag: FloatArray,
        f: FloatArray,
        lo: FloatArray,
        up: FloatArray,
        g: FloatArray,
        jac_block: tuple[int, int, int],
        eps: float,
        max_iter: int,
    ) -> None:
        n_x = h_diag.size
        m = n_x + g.shape[0]
        g0, g1, n_v = jac_block  # Jacobian rows g0:g1 of G, columns 0:n_v
        r0, r1 = n_x + g0, n_x + g1
        mask = np.zeros((m, n_x), dtype=bool)
        mask[np.arange(n_x), np.arange(n_x)] = True
        mask[n_x:, :] = g != 0.0
        mask[r0:r1, :n_v] = True
        a_full = np.vstack([np.eye(n_x), g])
        indptr = np.zeros(n_x + 1, dtype=np.int64)
        indices: list[int] = []
        data: list[float] = []
        jac_pos: list[int] = []
        jac_g_rows: list[int] = []
        jac_cols: list[int] = []
        for col in range(n_x):
            for row in np.flatnonzero(mask[:, col]):
                if r0 <= row < r1:
                    jac_pos.append(len(indices))
                    jac_g_rows.append(int(row) - n_x)
                    jac_cols.append(col)
                indices.append(int(row))
                data.append(float(a_full[row, col]))
            indptr[col + 1] = len(indices)
        self.nnz = len(indices)
        self._ax = np.array(data)
        self._jac_pos = np.array(jac_pos, dtype=np.int64)
        self._jac_src = (np.array(jac_g_rows, dtype=np.int64), np.array(jac_cols, dtype=np.int64))
        a_csc = sparse.csc_matrix(
            (self._ax.copy(), np.array(indices, dtype=np.int64), indptr), shape=(m, n_x)
        )
        if a_csc.nnz != self.nnz:
            raise RuntimeError("OSQP constraint matrix lost structural entries at set-up")
        p_csc = sparse.csc_matrix(
            (h_diag.copy(), np.arange(n_x, dtype=np.int64), np.arange(n_x + 1, dtype=np.int64)),
            shape=(n_x, n_x),
        )
        self._solver = osqp.OSQP()
        self._solver.setup(
            p_csc,
            f.copy(),
            a_csc,
            lo.copy(),
            up.copy(),
            verbose=False,
            polishing=False,
            warm_starting=True,
            eps_abs=eps,
            eps_rel=eps,
            max_iter=max_iter,
            adaptive_rho_interval=25,  # fixed (0 = time-based: not deterministic)
        )
        self._solved = int(osqp.SolverStatus.OSQP_SOLVED)
        # osqp 1.x's Python wrapper adds a large part of a tick on top of the solve (it
        # re-clips l/u, caches data for derivatives and builds an info namespace of every
        # field). Call the extension object it wraps when it has the expected methods, else
        # the wrapper.
        ext = getattr(self._solver, "_solver", None)
        needed = ("update_data_vec", "update_data_mat", "solve", "info", "solution")
        self._ext = ext if ext is not None and all(hasattr(ext, a) for a in needed) else None

    def solve(
        self, f: FloatArray, lo: FloatArray, up: FloatArray, g: FloatArray
    ) -> tuple[FloatArray | None, int]:
        ax = self._ax
        ax[self._jac_pos] = g[self._jac_src]
        ext = self._ext
        if ext is not None:
            # lo/up hold +-1e30 = OSQP_INFTY for "no bound": no clipping needed.
            ext.update_data_vec(q=f, l=lo, u=up)
            ext.update_data_mat(P_x=None, P_i=None, A_x=ax, A_i=None)
            ext.solve()
            status = int(ext.info.status_val)
            x = ext.solution.x
        else:
            solver = self._solver
            solver.update(q=f, l=lo, u=up, Ax=ax)
            res = solver.solve(raise_error=False)
            status = int(res.info.status_val)
            x = res.x
        if status != self._solved:
            return None, status
        return x, status
