"""Measurement graph: in-neighbour sets N_i and the matrix C0 of eq. (8).

C0 has m0 = 3 + E rows: rows 0..2 are the leaders' absolute rows e_i; then, for each follower
in ascending index and each of its in-neighbours in the listed order, one row e_j − e_i
(follower i measures r_j − r_i). ``edges[r − 3] == (i, j)``.
"""

from collections.abc import Mapping, Sequence, Set
from dataclasses import dataclass

import numpy as np

from estimator.errors import GraphError
from estimator.formation import N_LEADERS


@dataclass(frozen=True)
class MeasurementGraph:
    """Who measures whom.

    Attributes:
        n_agents: N.
        in_neighbours: per agent, the 0-based in-neighbour indices; ``()`` for leaders.
        edges: (follower, neighbour) pairs in C0 row order (rows 3, 4, …).
        c0: (m0, N) measurement matrix.
        n_rows: m0 = 3 + len(edges).
        table: the sets the scenario listed (per agent, 0-based), or None for proximity.
        n_neighbours: the proximity rule's set size.
        absent: agents taken out (lost vehicles, `among`): nobody measures them, a follower
            among them measures nobody; a leader's row stays in C0 and never arrives.
    """

    n_agents: int
    in_neighbours: tuple[tuple[int, ...], ...]
    edges: tuple[tuple[int, int], ...]
    c0: np.ndarray
    n_rows: int
    table: tuple[tuple[int, ...], ...] | None = None
    n_neighbours: int = 3
    absent: frozenset[int] = frozenset()
    ref_xy_m: np.ndarray | None = None  # (N, 2), for re-selection by distance
    start: tuple[tuple[int, ...], ...] | None = None  # the sets the run started with

    @property
    def _ref(self) -> np.ndarray:
        if self.ref_xy_m is None:
            raise GraphError("this graph keeps no reference positions to re-select by")
        return self.ref_xy_m

    def among(self, alive: Sequence[bool], *, reselect: bool = True) -> "MeasurementGraph":
        """The graph among the living agents (``alive`` (N,) bool).

        reselect (the default): by this graph's own rule. Proximity takes each living
        follower's `n_neighbours` nearest living agents (fewer if fewer live); a table keeps
        each follower's living members and tops its set back up to the listed size with the
        nearest living agents it does not list (ties to the lower index). Then, while some
        living follower has no chain to a living leader, the lowest such follower swaps its
        farthest in-neighbour for its nearest anchored living agent, so every survivor stays
        localizable whenever a leader lives. reselect=False: the sets only lose their dead
        members (the paper's fixed graph, for comparison); a follower may be left unanchored.
        """
        live = np.asarray(alive, dtype=bool)
        if live.shape != (self.n_agents,):
            raise GraphError(f"alive must have shape ({self.n_agents},), got {live.shape}")
        ref = self._ref
        sets: list[tuple[int, ...]] = [()] * N_LEADERS
        for i in range(N_LEADERS, self.n_agents):
            if not live[i]:
                sets.append(())
                continue
            if not reselect:  # the start's set, less its dead (a vehicle back gets it back)
                base = self.in_neighbours if self.start is None else self.start
                sets.append(tuple(j for j in base[i] if live[j]))
                continue
            if self.table is None:
                keep: list[int] = []
                size = self.n_neighbours
            else:
                keep = [j for j in self.table[i] if live[j]]
                size = len(self.table[i])
            others = [j for j in _by_distance(ref, i) if live[j] and j not in keep]
            sets.append(tuple(keep + others[: max(size - len(keep), 0)]))
        absent = frozenset(int(i) for i in np.flatnonzero(~live))
        graph = _assemble(ref, tuple(sets), self.table, self.n_neighbours, absent, self.start)
        if not reselect or all(i in absent for i in range(N_LEADERS)):
            return graph
        while graph.unanchored:
            loose = set(graph.unanchored)
            i = next(f for f in sorted(loose) if f >= N_LEADERS)
            anchor = next(j for j in _by_distance(ref, i) if live[j] and j not in loose)
            nbrs = list(sets[i])
            if nbrs:
                nbrs[-1] = anchor  # the farthest: sets are nearest first, table members first
            else:
                nbrs = [anchor]
            sets[i] = tuple(nbrs)
            graph = _assemble(ref, tuple(sets), self.table, self.n_neighbours, absent, self.start)
        return graph

    @property
    def unanchored(self) -> tuple[int, ...]:
        """Living agents with no chain of measurements to a living leader (0-based)."""
        loose = unanchored_agents(self.n_agents, self.edges, dead_leaders=self.absent)
        return tuple(i for i in loose if i not in self.absent)

    def rows_of(self, agent: int) -> tuple[int, ...]:
        """C0 row indices carrying agent ``agent``'s own measurements (0-based index)."""
        if not 0 <= agent < self.n_agents:
            raise GraphError(f"agent index {agent} is outside 0..{self.n_agents - 1}")
        if agent < N_LEADERS:
            return (agent,)
        return tuple(N_LEADERS + r for r, (i, _) in enumerate(self.edges) if i == agent)

    def c0_rows_of(self, agent: int) -> np.ndarray:
        """The C0 rows of one agent, shape (rows, N)."""
        return self.c0[list(self.rows_of(agent))]


def proximity_in_neighbours(ref_xy_m: object, n_neighbours: int = 3) -> tuple[tuple[int, ...], ...]:
    """Each follower's ``n_neighbours`` nearest agents in the reference configuration.

    Distances are Euclidean in the x-y plane; ties go to the lower index. Leaders get ``()``.
    """
    ref = np.asarray(ref_xy_m, dtype=float)
    if ref.ndim != 2 or ref.shape[1] != 2 or ref.shape[0] < N_LEADERS:
        raise GraphError(f"ref_xy_m must have shape (N ≥ 3, 2), got {ref.shape}")
    n = ref.shape[0]
    if isinstance(n_neighbours, bool) or not isinstance(n_neighbours, int | np.integer):
        raise GraphError(f"n_neighbours must be an integer, got {n_neighbours!r}")
    if n > N_LEADERS and not 1 <= n_neighbours <= n - 1:
        raise GraphError(f"n_neighbours must be in 1..{n - 1} for N = {n}, got {n_neighbours}")
    out: list[tuple[int, ...]] = [()] * N_LEADERS
    for i in range(N_LEADERS, n):
        out.append(_by_distance(ref, i)[:n_neighbours])
    return tuple(out)


def _by_distance(ref: np.ndarray, i: int) -> tuple[int, ...]:
    """Every agent but i, nearest to i first in the x-y plane; ties go to the lower index."""
    diff = ref - ref[i]
    d = np.sqrt(np.einsum("jk,jk->j", diff, diff))
    d[i] = np.inf
    order = np.lexsort((np.arange(len(ref)), d))  # by distance, then by index
    return tuple(int(j) for j in order[:-1])


def _normalise_sets(
    in_neighbours: Sequence[Sequence[int]] | Mapping[int, Sequence[int]], n: int
) -> tuple[tuple[int, ...], ...]:
    n_f = n - N_LEADERS
    if isinstance(in_neighbours, Mapping):
        keys = list(in_neighbours.keys())
        for key in keys:
            if isinstance(key, bool) or not isinstance(key, int | np.integer):
                raise GraphError(f"in_neighbours key {key!r} must be a follower index")
            if not N_LEADERS <= key < n:
                raise GraphError(
                    f"in_neighbours key {key} (agent {key + 1}) is not a follower; "
                    f"followers are indices {N_LEADERS}..{n - 1}"
                )
        missing = [i + 1 for i in range(N_LEADERS, n) if i not in in_neighbours]
        if missing:
            raise GraphError(f"in_neighbours has no set for followers (agent ids) {missing}")
        sets = [in_neighbours[i] for i in range(N_LEADERS, n)]
    else:
        sets = list(in_neighbours)
        if len(sets) == n:  # one entry per agent: leaders' entries must be empty
            for i in range(N_LEADERS):
                if len(sets[i]) != 0:
                    raise GraphError(
                        f"leader {i + 1} must have no in-neighbours (it measures itself), "
                        f"got {list(sets[i])}"
                    )
            sets = sets[N_LEADERS:]
        elif len(sets) != n_f:
            raise GraphError(
                f"in_neighbours needs one set per follower ({n_f}) or per agent ({n}), "
                f"got {len(sets)}"
            )
    out: list[tuple[int, ...]] = [()] * N_LEADERS
    for i, raw in zip(range(N_LEADERS, n), sets, strict=True):
        members = list(raw)
        if len(members) < 1:
            raise GraphError(f"follower {i + 1} has no in-neighbours; it needs at least 1")
        seen: set[int] = set()
        for j in members:
            if isinstance(j, bool) or not isinstance(j, int | np.integer):
                raise GraphError(f"follower {i + 1}: in-neighbour {j!r} is not an agent index")
            j = int(j)
            if not 0 <= j < n:
                raise GraphError(
                    f"follower {i + 1}: in-neighbour index {j} is unknown (valid 0..{n - 1})"
                )
            if j == i:
                raise GraphError(f"follower {i + 1} lists itself as an in-neighbour")
            if j in seen:
                raise GraphError(f"follower {i + 1} lists in-neighbour agent {j + 1} twice")
            seen.add(j)
        out.append(tuple(int(j) for j in members))
    return tuple(out)


def unanchored_agents(
    n_agents: int, edges: Sequence[tuple[int, int]], dead_leaders: Set[int] = frozenset()
) -> tuple[int, ...]:
    """Agents with no chain of relative measurements to a leader (0-based, sorted).

    The fusion center combines every row, so a chain may run either way along an edge: an
    agent is anchored when its connected component of the measurement graph (edges taken
    undirected) contains a leader whose own row arrives (not in ``dead_leaders``). These are
    exactly the agents in ker C0.
    """
    adj: list[list[int]] = [[] for _ in range(n_agents)]
    for i, j in edges:
        adj[i].append(j)
        adj[j].append(i)
    anchored = [False] * n_agents
    stack = [i for i in range(min(N_LEADERS, n_agents)) if i not in dead_leaders]
    for s in stack:
        anchored[s] = True
    while stack:
        v = stack.pop()
        for w in adj[v]:
            if not anchored[w]:
                anchored[w] = True
                stack.append(w)
    return tuple(i for i in range(n_agents) if not anchored[i])


def build_graph(
    ref_xy_m: object,
    in_neighbours: Sequence[Sequence[int]] | Mapping[int, Sequence[int]] | None = None,
    n_neighbours: int = 3,
    *,
    require_localizable: bool = True,
) -> MeasurementGraph:
    """Build and validate the measurement graph.

    Args:
        ref_xy_m: (N, 2) reference positions (m); used for proximity and for N.
        in_neighbours: None → the ``n_neighbours`` nearest agents (the paper's proximity
            graph); else one sequence of 0-based indices per follower (or per agent, leaders
            empty), or a mapping follower index → neighbours.
        n_neighbours: neighbours per follower for the proximity graph.
        require_localizable: raise if some follower has no chain of measurements to a
            leader (always True in normal use; False only to study such graphs).

    Raises:
        GraphError: a neighbour that is the follower itself, unknown or repeated; an empty
            set; wrong set count; an unlocalizable follower.
    """
    ref = np.asarray(ref_xy_m, dtype=float)
    if ref.ndim != 2 or ref.shape[1] != 2 or ref.shape[0] < N_LEADERS:
        raise GraphError(f"ref_xy_m must have shape (N ≥ 3, 2), got {ref.shape}")
    n = ref.shape[0]
    if in_neighbours is None:
        sets = proximity_in_neighbours(ref, n_neighbours)
    else:
        sets = _normalise_sets(in_neighbours, n)
    table = None if in_neighbours is None else sets
    graph = _assemble(ref, sets, table, n_neighbours, frozenset(), sets)
    if require_localizable:
        lost = graph.unanchored
        if lost:
            ids = [i + 1 for i in lost]
            raise GraphError(
                f"followers (agent ids) {ids} have no chain of relative measurements back to "
                "a leader: they only measure each other, so their common position is "
                "unobservable; add an in-neighbour linking them to the rest"
            )
    return graph


def _assemble(
    ref: np.ndarray,
    sets: tuple[tuple[int, ...], ...],
    table: tuple[tuple[int, ...], ...] | None,
    n_neighbours: int,
    absent: frozenset[int],
    start: tuple[tuple[int, ...], ...] | None,
) -> MeasurementGraph:
    """The graph of these in-neighbour sets: edges in C0 row order and C0 itself."""
    n = len(sets)
    edges = tuple((i, j) for i in range(N_LEADERS, n) for j in sets[i])
    m0 = N_LEADERS + len(edges)
    c0 = np.zeros((m0, n))
    c0[np.arange(N_LEADERS), np.arange(N_LEADERS)] = 1.0
    for r, (i, j) in enumerate(edges):
        c0[N_LEADERS + r, j] += 1.0
        c0[N_LEADERS + r, i] -= 1.0
    c0.setflags(write=False)
    ref = np.array(ref, dtype=float)
    ref.setflags(write=False)
    return MeasurementGraph(n, sets, edges, c0, m0, table, n_neighbours, absent, ref, start)
