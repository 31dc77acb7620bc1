"""The test run's settings: one torch thread and the hypothesis profile (:mod:`tests.profiles`)."""

import torch as th
from hypothesis import settings

from tests.profiles import PROFILE

# The learning tests are sized for one thread; torch's default of one thread per core makes the suite
# several times slower on a loaded machine.
th.set_num_threads(1)
settings.load_profile(PROFILE)
