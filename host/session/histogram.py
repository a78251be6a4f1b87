"""A duration histogram of fixed size: the session's per-period figures (the loop's work per
pacing period, each stage's share) over a run of any length in constant memory.

A session at 100 pacing periods a second that kept every period's duration in a list grew by
about 30 KB/s (nine floats a period); over an hour of teleoperation that is 100 MB for a few
figures. :class:`DurationHistogram` keeps counts in logarithmic bins instead: bin ``i`` holds
durations in [lo·rᶦ⁻¹, lo·rᶦ) with r = 1 + ``rel`` (1 % by default), so a percentile is known
to within ``rel`` of its value, while the count, the sum (so the mean) and the maximum are
exact. Durations below ``lo`` (100 ns, including zero) fall in bin 0 and read as zero; above
``hi`` (1000 s) in the last bin (the exact maximum is kept beside it).
"""

from __future__ import annotations

import math

__all__ = ["DurationHistogram"]


class DurationHistogram:
    """Counts of durations [s] in logarithmic bins (module doc)."""

    def __init__(self, lo: float = 1e-7, hi: float = 1e3, rel: float = 0.01) -> None:
        if not (0.0 < lo < hi and rel > 0.0):
            raise ValueError(f"need 0 < lo < hi and rel > 0, got lo={lo}, hi={hi}, rel={rel}")
        self.lo = lo
        self._log_r = math.log1p(rel)
        self._n_bins = int(math.ceil(math.log(hi / lo) / self._log_r)) + 2
        self.counts = [0] * self._n_bins
        self.count = 0
        self.total = 0.0
        self.max = 0.0

    def add(self, seconds: float) -> None:
        if seconds < self.lo or not math.isfinite(seconds):  # zero, or not a duration
            i = 0 if not seconds > 0 else self._n_bins - 1
        else:
            i = min(self._n_bins - 1, 1 + int(math.log(seconds / self.lo) / self._log_r))
        self.counts[i] += 1
        self.count += 1
        if math.isfinite(seconds):
            self.total += seconds
            self.max = max(self.max, seconds)

    def _value(self, i: int) -> float:
        """The representative of bin ``i``: its geometric centre (0 for bin 0)."""
        if i == 0:
            return 0.0
        if i == self._n_bins - 1:
            return self.max
        return min(self.max, self.lo * math.exp((i - 0.5) * self._log_r))

    def _order_statistic(self, k: int) -> float:
        """The ``k``-th smallest duration (0-based), to the bins' resolution (the largest is
        exact)."""
        if k >= self.count - 1:
            return self.max
        seen = 0
        for i, c in enumerate(self.counts):
            seen += c
            if seen > k:
                return self._value(i)
        return self.max

    def percentile(self, q: float) -> float:
        """The ``q``-th percentile [s] (numpy's linear interpolation between the order
        statistics, each known to the bins' resolution); NaN when empty."""
        if self.count == 0:
            return math.nan
        r = (self.count - 1) * min(100.0, max(0.0, q)) / 100.0
        k = int(math.floor(r))
        lo = self._order_statistic(k)
        if r == k:
            return lo
        return lo + (r - k) * (self._order_statistic(k + 1) - lo)

    def mean(self) -> float:
        return self.total / self.count if self.count else math.nan
