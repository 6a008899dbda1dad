"""`python -m mgmm_jax.convert ROOT OUT_DIR [--families ...]`: convert the published benchmark
folder to `mgmm-scene/1` files (see `mgmm_jax.world.published.main`).

The same command as `python -m mgmm_jax.world.published`, from a module that the package's
own import does not load first (running a module that `import mgmm_jax` has already
imported makes Python warn).
"""

import sys

from mgmm_jax.world.published import main

if __name__ == "__main__":
    sys.exit(main())
