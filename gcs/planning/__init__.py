"""Planning for the formation: obstacles, grid A*, line-of-sight pruning, quintic trajectories.

Modules: `obstacles` (boxes, vertical cylinders, signed distances), `astar` (grid search and
pruning into waypoints), `quintic` (the paper's β(τ) and its derivatives), `trajectory` (leader
desired positions under a homogeneous transformation), `plan` (A* once per scenario, then a
trajectory for each candidate total time T).
"""
