"""Controllers: the interface, PD and inverse-dynamics baselines, the supervisor, the AFNC (eq. 11).

Modules (imports run downwards): :mod:`.base` (the interface ``simulate`` drives, the PD-like term, the
fixed baselines), :mod:`.supervisor` (the envelope supervisor), :mod:`.network` (eq. 11: the learned
feed-forward and the law's block step, shared by the RBF baseline and the AFNC; every fast form of eq. 11
beside its tensor reference), :mod:`.float_plan` (what the AFNC prepares once for its float path),
:mod:`.sensor_rules` (what the AFNC takes from its sensor: the filter's window, the learner's error
floor), :mod:`.learning_rules` (what it takes from the closed loop: the learner's memory while the arm
tracks badly, one width shrink per filter window), :mod:`.afnc_config` (``AFNCConfig``, its recommended
preset), :mod:`.afnc` (``AFNC``).
"""

from importlib import import_module as _import_module

from .afnc import *  # noqa: F403
from .base import *  # noqa: F403
from .learning_rules import *  # noqa: F403
from .network import *  # noqa: F403
from .sensor_rules import *  # noqa: F403
from .supervisor import *  # noqa: F403

# the public names of each module (its __all__), so a name made public there is exported here too
__all__ = [
    name
    for _m in ("afnc", "base", "learning_rules", "network", "sensor_rules", "supervisor")
    for name in _import_module(f"{__name__}.{_m}").__all__
]
