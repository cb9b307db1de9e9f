"""Controllers: the interface, PD and inverse-dynamics baselines, the supervisor, the AFNC (eq. 11)."""

from .afnc import (
    AFNC,
    PD_READINGS,
    W0_POLICIES,
    AFNCConfig,
    Controller,
    InverseDynamicsController,
    PDController,
    RBFController,
    Supervisor,
    pd_gain_matrix,
)

__all__ = [
    "AFNC",
    "AFNCConfig",
    "Controller",
    "InverseDynamicsController",
    "PDController",
    "PD_READINGS",
    "RBFController",
    "Supervisor",
    "W0_POLICIES",
    "pd_gain_matrix",
]
