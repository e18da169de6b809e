"""The product's planning: waypoints, TSP tours, the cleaning sweep, timed trajectories."""
