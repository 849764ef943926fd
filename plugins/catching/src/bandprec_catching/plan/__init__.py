"""Planning: the catching networks, their NumPy inference, the a-posteriori refinements, the planner."""
