"""The latency histogram: percentiles within a bin's 2 % of the exact ones, merged across workers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from monitor.latency import RATIO, LatencyHistogram


def test_percentiles_merge_and_json():
    rng = np.random.default_rng(3)
    a, b = rng.lognormal(-5.0, 1.0, 20_000), rng.lognormal(-3.0, 0.5, 5_000)
    ha, hb = LatencyHistogram(), LatencyHistogram()
    for x in a:
        ha.add(float(x))
    for x in b:
        hb.add(float(x))
    ha.merge(LatencyHistogram(json.loads(json.dumps(hb.counts))))  # as a worker reports it
    both = np.sort(np.concatenate([a, b]))
    for q in (0.5, 0.9, 0.99):
        exact = both[int(q * len(both))]
        assert exact <= ha.quantile_s(q) <= exact * RATIO ** 2
    assert ha.n == len(both)
    empty = LatencyHistogram()
    assert math.isnan(empty.quantile_s(0.99))
    empty.add(0.0)  # a clock that did not move
    assert empty.quantile_s(0.5) == pytest.approx(1e-5)
