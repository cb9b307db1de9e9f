"""Controllers: the interface, PD and inverse-dynamics baselines, the supervisor, the AFNC (eq. 11).

Modules (imports run downwards): :mod:`.base` (the interface ``simulate`` drives, the PD-like term, the
fixed baselines), :mod:`.supervisor` (the envelope supervisor), :mod:`.network` (eq. 11: the learned
feed-forward and the law's block step, shared by the RBF baseline and the AFNC; every fast form of eq. 11
beside its tensor reference), :mod:`.float_plan` (what the AFNC prepares once for its float path),
:mod:`.afnc` (``AFNCConfig``, its recommended preset, ``AFNC``).
"""

from .afnc import AFNC, DEFAULT_GFNN, W0_POLICIES, AFNCConfig
from .base import PD_READINGS, Controller, InverseDynamicsController, PDController, defined_in, pd_gain_matrix
from .network import AdaptiveNetworkController, RBFController
from .supervisor import Supervisor

__all__ = [
    "AFNC",
    "AFNCConfig",
    "AdaptiveNetworkController",
    "Controller",
    "DEFAULT_GFNN",
    "InverseDynamicsController",
    "PDController",
    "PD_READINGS",
    "RBFController",
    "Supervisor",
    "W0_POLICIES",
    "defined_in",
    "pd_gain_matrix",
]
