"""The adaptive law: eq. (14) rate, the projected step of eq. (17) and its kernels, P of eq. (15).

Modules: :mod:`.kernels` (the functional kernels of eqs. 14 and 17, the reference ``projected_step`` and its
NumPy and factored forms behind one dispatch), :mod:`.law` (``AdaptiveLaw``, the Optimizer over a G-FNN's
weight that calls them), :mod:`.lyapunov` (eq. 15's P and the matrices of eqs. 12-13).
"""

from importlib import import_module as _import_module

from .kernels import *  # noqa: F403
from .law import *  # noqa: F403
from .lyapunov import *  # noqa: F403

# the public names of each module (its __all__), so a name made public there is exported here too
__all__ = [
    name for _m in ("kernels", "law", "lyapunov") for name in _import_module(f"{__name__}.{_m}").__all__
]
