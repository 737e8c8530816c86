"""The optimiser: vehicle models, costs, constraints, geometry, reference curves, the problem and the
CILQR solver. numpy, scipy and numba only: nothing here knows the simulator, the scene or a plot."""
