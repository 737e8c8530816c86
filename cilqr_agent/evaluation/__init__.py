"""Closed-loop episodes and their evaluation over seeds: drivers, metrics, failure capture, replay, soak,
the runner (process pool or Ray), the report and the plots."""
