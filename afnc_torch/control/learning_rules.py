"""How the AFNC's learner follows the closed loop: its memory while the arm tracks badly, and how often
one rule's widths may shrink under the "filtered" reading (docs/sensing.md, "After a change").

* :class:`TrackingMemory`: the learner's forgetting per sample, lambda_0 while the worse joint's tracking
  error, averaged over the learner's own memory, is at most ``error_ref`` (rad), and lambda_0^p beyond
  it, p = that average / error_ref, at most :data:`SHORTEST` (the memory at most halved). A payload
  picked up or a cold start leaves the learner with samples of a plant that is no longer there, or of
  the arm far off its path; a shorter memory drops them sooner. It is the closed loop's error, not the
  learner's: the learner's a-priori error stays small after a change (it fits its newest targets within
  a few samples) while the arm still tracks 0.2 rad off. One shortening lasts at most
  :func:`flush_samples` samples: by then the configured memory alone weighs every sample from before
  the change below the least-squares prior (1 / p0), so a shorter memory has nothing left to drop and
  only adds variance (measured: without the bound, arms that settle above ``error_ref`` after the change
  keep the halved memory and 3-4 of 64 diverge in trials 8-10; docs/sensing.md "After a change").
* :func:`width_every`: one width shrink per rule per filter window, ceil((2N + 1) / learn_every) samples
  (``GFNNConfig.width_every``): the "filtered" reading's consecutive samples share most of their 2N + 1
  control steps, so they are not independent evidence for narrowing the same rule again.
"""

from __future__ import annotations

import math

__all__ = ["SHORTEST", "TrackingMemory", "flush_samples", "width_every"]

#: the largest exponent on lambda_0: the memory (1 / (1 - lambda) samples) shortens at most to half.
#: Measured: 2.5 lets 14 of 32 payload-step tasks diverge, 1.5 recovers too slowly (docs/sensing.md)
SHORTEST = 2.0


def flush_samples(base: float, p0: float) -> int | None:
    """The samples after which forgetting ``base`` per sample weighs an old sample below the
    least-squares prior 1 / ``p0`` (the weight of a fresh unknown, ``GFNNConfig.rls_p0``):
    ceil(ln p0 / ln(1 / base)), 180 for 0.95 and 1e4. None for base = 1 (nothing is forgotten) or p0 <= 1
    (any sample already weighs more than the prior)."""
    if not 0 < base <= 1 or not (math.isfinite(p0) and p0 > 0):
        raise ValueError(f"need 0 < base <= 1 and a finite p0 > 0, got {base!r}, {p0!r}")
    if base == 1.0 or p0 <= 1.0:
        return None
    return math.ceil(math.log(p0) / -math.log(base))  # (>= 1: both logs positive here)


def width_every(filter_steps: int, learn_every: int) -> int:
    """Samples per "filtered" window: ceil((2N + 1) / learn_every) (5 for N = 20 and samples every 10
    steps, 3 for N = 10)."""
    return max(1, math.ceil((2 * int(filter_steps) + 1) / int(learn_every)))


class TrackingMemory:
    """The learner's forgetting per sample from the closed loop's tracking error (module docstring).

    Args:
        base: lambda_0, the configured forgetting per sample (after ``memory_period``), in (0, 1].
        error_ref: the tracking error (rad, worse joint) up to which the memory stays as configured.
        p0: the learner's prior covariance (``GFNNConfig.rls_p0``): one shortening lasts at most
            :func:`flush_samples` (base, p0) samples in a row (None: unbounded, the rule without it).

    :meth:`forgetting` takes the worse joint's |e| at the sample and returns the sample's lambda; the
    average it keeps is a mean square with the weights of the configured memory, (1 - lambda_0) on the
    newest, started from the first sample's square. It acts only once armed (the average at most
    ``error_ref`` once); after ``max_run`` shortened samples in a row it disarms (lambda_0 again) until
    the average is back within ``error_ref``. :meth:`reset` forgets it (a new run). ``shortened``
    counts the samples of the run with a shortened memory (a diagnostic: ``afnc reproduce``'s
    summary.json and ``afnc tasks``' results report it).
    """

    def __init__(self, base: float, error_ref: float, p0: float | None = None) -> None:
        if not (0 < base <= 1) or not (math.isfinite(error_ref) and error_ref > 0):
            raise ValueError(f"need 0 < base <= 1 and error_ref > 0, got {base!r}, {error_ref!r}")
        self.base = float(base)
        self.error_ref = float(error_ref)
        #: the longest run of shortened samples (None: unbounded)
        self.max_run = None if p0 is None else flush_samples(self.base, float(p0))
        self.reset()

    def reset(self) -> None:
        self.mean_square: float | None = None
        self.armed = False
        self.shortened = 0
        self.run = 0  # shortened samples in a row (the current shortening)

    def forgetting(self, error: float) -> float:
        """lambda for the sample at which the worse joint's tracking error is ``error`` (rad, >= 0)."""
        e2 = error * error
        ms = self.mean_square
        a = 1.0 - self.base
        ms = self.mean_square = e2 if ms is None else ms + a * (e2 - ms)
        p = math.sqrt(ms) / self.error_ref
        if not p > 1.0:  # (NaN: as configured)
            self.armed = self.armed or p <= 1.0
            self.run = 0
            return self.base
        if not self.armed:
            return self.base
        if self.max_run is not None and self.run >= self.max_run:  # the change is flushed: disarm
            self.armed = False
            self.run = 0
            return self.base
        self.run += 1
        self.shortened += 1
        return self.base ** min(p, SHORTEST)
