"""Hypothesis profiles: ``HYPOTHESIS_PROFILE=fuzz python -m pytest tests/test_robustness.py -k observation``
runs the observation fuzz test with 10,000 examples (outside CI; CI keeps each test's short count)."""

import os

from hypothesis import settings

settings.register_profile("fuzz", max_examples=10_000, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))
