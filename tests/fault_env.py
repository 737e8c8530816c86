"""A test-only env: highway-fast-v0 whose episodes fail on purpose where environment variables say.

Evaluations name it ``fault_env:cilqr-test-faulty-v0``, so every worker process (a pool's or Ray's, which
inherit the variables) imports this module and registers the id too. With no variable set it is
highway-fast-v0.

* ``FAULT_ENV_RAISE_SEED=S``: the episode of seed ``S`` raises ``RuntimeError`` at its second step.
* ``FAULT_ENV_DIE_SEED=S``: the process running the episode of seed ``S`` kills itself (SIGKILL) at the
  episode's first step, every time.
* ``FAULT_ENV_DIE_ONCE_SEED=S`` with ``FAULT_ENV_DIE_ONCE=PATH``: the same, but only while ``PATH`` does not
  exist (it is created just before): one death, then the retry runs.
* ``FAULT_ENV_HANG_SEED=S``: the episode of seed ``S`` sleeps at its reset until its process is killed.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import gymnasium as gym
from highway_env.envs.highway_env import HighwayEnvFast

ENV_ID = "cilqr-test-faulty-v0"
QUALIFIED_ID = f"fault_env:{ENV_ID}"


def _is(variable: str, seed) -> bool:
    value = os.environ.get(variable)
    return value is not None and seed is not None and int(value) == int(seed)


class FaultyHighway(HighwayEnvFast):
    def reset(self, *, seed=None, options=None):
        self._fault_seed, self._fault_steps = seed, 0
        if _is("FAULT_ENV_HANG_SEED", seed):
            while True:
                time.sleep(1.0)
        return super().reset(seed=seed, options=options)

    def step(self, action):
        seed = getattr(self, "_fault_seed", None)
        self._fault_steps = getattr(self, "_fault_steps", 0) + 1
        if _is("FAULT_ENV_DIE_SEED", seed):
            os.kill(os.getpid(), signal.SIGKILL)
        if _is("FAULT_ENV_DIE_ONCE_SEED", seed) and not Path(os.environ["FAULT_ENV_DIE_ONCE"]).exists():
            Path(os.environ["FAULT_ENV_DIE_ONCE"]).touch()
            os.kill(os.getpid(), signal.SIGKILL)
        if _is("FAULT_ENV_RAISE_SEED", seed) and self._fault_steps == 2:
            raise RuntimeError(f"injected fault at step 2 of seed {seed}")
        return super().step(action)


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point=FaultyHighway)
