"""Training side of pew-nav (torch): data sets, networks, DDPG/DQN, baselines, evaluation."""

import os

# libgomp's idle worker threads busy-wait (measured: an idle OpenMP worker of the LL trainer
# burnt a whole core at a barrier while the main thread trained on one torch thread). On the
# two shared cores every training job and test runs on, that spinning halves everyone else's
# speed. Passive waiting costs nothing measurable for our single-threaded loops. This must be
# set before torch loads libgomp, so it lives in the package's first import.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

try:  # gymnasium comes with the train extra; without it there is nothing to register
    import gymnasium as _gymnasium  # noqa: F401
except ImportError:
    pass
else:
    from training.envs.gym_register import register_envs

    register_envs()
