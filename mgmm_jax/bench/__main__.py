"""`python -m mgmm_jax.bench`: see mgmm_jax.bench."""

import sys

from mgmm_jax.bench.cli import main

sys.exit(main())
