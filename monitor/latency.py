"""Receipt-to-publish latency over a service's whole run, in constant memory.

A histogram of bins 2 % wide (bin ``k ≥ 1`` holds latencies in ``[BASE_S·RATIO^(k−1),
BASE_S·RATIO^k)``, bin 0 everything up to ``BASE_S``), so a percentile read from it is
within 2 % of the true one however long the service runs and however many updates it
handles. A worker reports its bins (``counts``, bin → count) and ``uavmon bench service``
adds the workers' together for the fleet's percentiles.
"""

from __future__ import annotations

import math

BASE_S = 1e-5
RATIO = 1.02
_SCALE = 1.0 / math.log(RATIO)


class LatencyHistogram:
    def __init__(self, counts: dict[int, int] | None = None):
        self.counts: dict[int, int] = {int(k): c for k, c in (counts or {}).items()}  # JSON: str keys

    @property
    def n(self) -> int:
        return sum(self.counts.values())

    def add(self, latency_s: float) -> None:
        k = int(math.log(latency_s / BASE_S) * _SCALE) + 1 if latency_s > BASE_S else 0
        self.counts[k] = self.counts.get(k, 0) + 1

    def merge(self, other: "LatencyHistogram") -> None:
        for k, c in other.counts.items():
            self.counts[k] = self.counts.get(k, 0) + c

    def quantile_s(self, q: float) -> float:
        """The ``q`` quantile (the upper edge of its bin); NaN with nothing added."""
        n = self.n
        if not n:
            return math.nan
        rank, seen = q * n, 0
        for k in sorted(self.counts):
            seen += self.counts[k]
            if seen > rank or seen == n:
                return BASE_S * RATIO ** k
        return math.nan  # not reached
