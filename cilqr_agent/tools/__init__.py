"""Developer tools: the solver benchmark and the IPOPT baseline it compares against."""
