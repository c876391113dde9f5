"""SAFE-TAXI companion: the program on each aircraft's companion computer, and the
shared algorithms in ``companion.safetaxi``."""
import os

# The controller's linear algebra is on 30 x 30 matrices: BLAS threads only add
# latency and steal the other core from the rest of the companion.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
