"""Steady-state covariance of the per-axis filter: the filter's discrete algebraic Riccati eq.

    P = F P Fᵀ − F P Cᵀ (C P Cᵀ + R)⁻¹ C P Fᵀ + Q,   R = r I,

solved either with scipy's ``solve_discrete_are`` (fine for small N; it grows like N^3.3) or
with a structure-preserving doubling algorithm (SDA, Chu–Fan–Lin 2004), which converges
quadratically in a handful of iterations and only needs n×n algebra even when C has more rows
than the state (here C has ~3n rows). Results are cached by their inputs.
"""

import hashlib
from collections import OrderedDict

import numpy as np
import scipy.linalg
import scipy.sparse

from estimator.errors import FilterError

RICCATI_METHODS = ("auto", "scipy", "doubling")
# Above this state size the doubling iteration is much faster than scipy's QZ-based solver.
_AUTO_SCIPY_MAX_STATES = 160


def _sym(a: np.ndarray) -> np.ndarray:
    return 0.5 * (a + a.T)


def information_matrix(c: np.ndarray, r_var: float) -> np.ndarray:
    """Cᵀ C / r as a dense array, formed sparsely (C has ≤ 2 nonzeros per row)."""
    cs = scipy.sparse.csr_array(c)
    return np.asarray((cs.T @ cs).toarray()) / r_var


def doubling_dare(
    f: np.ndarray, j: np.ndarray, q: np.ndarray, *, tol: float = 1e-13, max_iter: int = 60
) -> np.ndarray:
    """Prior steady-state covariance by SDA.

    Solves P = F P (I + J P)⁻¹ Fᵀ + Q with J = Cᵀ R⁻¹ C (equivalent to the DARE above by the
    matrix-inversion lemma). Iterates A ← A(I+GH)⁻¹A, G ← G + A(I+GH)⁻¹GAᵀ,
    H ← H + Aᵀ H (I+GH)⁻¹ A from A = Fᵀ, G = J, H = Q; H converges to P.
    """
    n = f.shape[0]
    a = np.array(f.T, dtype=float)
    g = np.array(j, dtype=float)
    h = np.array(q, dtype=float)
    eye = np.eye(n)
    for _ in range(max_iter):
        lu = scipy.linalg.lu_factor(eye + g @ h, check_finite=False)
        w_a = scipy.linalg.lu_solve(lu, a, check_finite=False)
        w_g = scipy.linalg.lu_solve(lu, g, check_finite=False)
        h_new = _sym(h + a.T @ (h @ w_a))
        g = _sym(g + a @ w_g @ a.T)
        a = a @ w_a
        change = np.linalg.norm(h_new - h) / max(np.linalg.norm(h_new), 1e-300)
        h = h_new
        if change <= tol:
            return h
    raise FilterError(f"doubling Riccati iteration did not converge in {max_iter} iterations")


def steady_state_prior(
    f: np.ndarray, c: np.ndarray, q_var: float, r_var: float, method: str = "auto"
) -> np.ndarray:
    """Prior steady-state covariance P⁻∞ (n×n) for Q = q_var I, R = r_var I."""
    if method not in RICCATI_METHODS:
        raise FilterError(f"riccati method {method!r} is unknown; use one of {RICCATI_METHODS}")
    n = f.shape[0]
    if method == "auto":
        method = "scipy" if n <= _AUTO_SCIPY_MAX_STATES else "doubling"
    q = q_var * np.eye(n)
    if method == "scipy":
        p = scipy.linalg.solve_discrete_are(f.T, c.T, q, r_var * np.eye(c.shape[0]))
        return _sym(p)
    return doubling_dare(f, information_matrix(c, r_var), q)


def posterior_from_prior(p_prior: np.ndarray, c: np.ndarray, r_var: float) -> np.ndarray:
    """P⁺ = (P⁻⁻¹ + Cᵀ C / r)⁻¹, the information-form measurement update."""
    n = p_prior.shape[0]
    info = scipy.linalg.cho_solve(scipy.linalg.cho_factor(p_prior), np.eye(n))
    info = _sym(info) + information_matrix(c, r_var)
    return _sym(scipy.linalg.cho_solve(scipy.linalg.cho_factor(info), np.eye(n)))


class SteadyStateCache:
    """Bounded LRU cache of (P⁻∞, P⁺∞) keyed by a hash of (F, C, q, r, method)."""

    def __init__(self, max_entries: int = 8) -> None:
        self._max = max_entries
        self._store: OrderedDict[str, tuple[np.ndarray, np.ndarray]] = OrderedDict()

    @staticmethod
    def key(f: np.ndarray, c: np.ndarray, q_var: float, r_var: float, method: str) -> str:
        """Hash of the inputs that determine the steady state."""
        h = hashlib.sha256()
        for arr in (f, c):
            a = np.ascontiguousarray(arr, dtype=float)
            h.update(str(a.shape).encode())
            h.update(a.tobytes())
        h.update(np.array([q_var, r_var]).tobytes())
        h.update(method.encode())
        return h.hexdigest()

    def get(
        self, f: np.ndarray, c: np.ndarray, q_var: float, r_var: float, method: str = "auto"
    ) -> tuple[np.ndarray, np.ndarray]:
        """(P⁻∞, P⁺∞), computed once per distinct input."""
        k = self.key(f, c, q_var, r_var, method)
        if k in self._store:
            self._store.move_to_end(k)
            return self._store[k]
        prior = steady_state_prior(f, c, q_var, r_var, method)
        post = posterior_from_prior(prior, c, r_var)
        prior.setflags(write=False)
        post.setflags(write=False)
        self._store[k] = (prior, post)
        while len(self._store) > self._max:
            self._store.popitem(last=False)
        return prior, post

    def __len__(self) -> int:
        return len(self._store)
