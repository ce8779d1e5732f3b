"""newtoncarry: teams of quadrupeds with arms carrying one payload, on Newton + JAX.

Warp (the simulation) and JAX (the learner) share one GPU. JAX would otherwise
pre-allocate 75 % of its memory at start-up and starve Warp, so unless the user chose
otherwise, JAX allocates on demand.
"""

import os

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

__version__ = "0.1.0"
