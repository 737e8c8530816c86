"""One planning step on a scene: scene types and their snapshot file format, obstacle prediction, the
candidate-lane planner and the closed-loop behaviour (lane choice, warm starts, fallbacks). Builds on
:mod:`cilqr_agent.core`; simulator-free."""
