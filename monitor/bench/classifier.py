"""``uavmon bench classifier``: the cost of recognising the state of one vehicle update.

In: one simulated flight (seeded; ``--rate`` Hz, ``--duration`` s, ``--type``), run through
the service's conversion and ``StreamingPreprocessor`` (untimed). Out: the wall time of ``DagSvmClassifier.classify(track)`` per update —
incremental features + standardise/PCA + the four SVM evaluations of the DAG path + the
hysteresis — mean, median and p99 in µs, with the split between the feature stage and the
PCA/DAG stage, and (for reference) the preprocessing cost per sample.

A benchmark, not a test: it prints figures and never fails on them (target ≤ 200 µs).
"""

from __future__ import annotations

import argparse
import gc
import time

import numpy as np


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default="", help="model file (default: the shipped model)")
    p.add_argument("--rate", type=float, default=10.0, help="telemetry rate, Hz (default 10)")
    p.add_argument("--duration", type=float, default=300.0, help="simulated seconds (default 300)")
    p.add_argument("--type", default="fixed_wing", choices=["multicopter", "fixed_wing"])
    p.add_argument("--seed", type=int, default=1)


def _summary(name: str, us: np.ndarray) -> str:
    return (f"{name:<34} mean {us.mean():7.1f} µs   median {np.median(us):7.1f} µs   "
            f"p99 {np.percentile(us, 99):7.1f} µs   ({len(us)} updates)")


def run(args: argparse.Namespace) -> int:
    from monitor.convert import samples_from_mavlink
    from monitor.errors import TelemetryRejected
    from monitor.geo import LocalFrame
    from monitor.preprocess import StreamingPreprocessor
    from monitor.sim import SimSpec, simulate
    from monitor.track import Track
    from plugins.dagsvm import DagSvmClassifier

    spec = SimSpec(vehicles=1, seed=args.seed, duration_s=args.duration, rate_hz=args.rate,
                   vehicle_types=(args.type,))
    stream, _truth = simulate(spec)
    samples = list(samples_from_mavlink(stream))
    frame = LocalFrame(samples[0].lat_deg, samples[0].lon_deg, samples[0].alt_m)

    def timed_pass(stage):
        """Preprocess every sample (untimed) and time ``stage(track)`` after each update."""
        pre, track = StreamingPreprocessor(), Track(600)
        times, t_pre = [], []
        for s in samples:
            t0 = time.perf_counter()
            try:
                n = pre.update(s, frame, track)
            except TelemetryRejected:
                continue
            t1 = time.perf_counter()
            t_pre.append(t1 - t0)
            if n:
                stage(track, times)
        return np.asarray(times) * 1e6, np.asarray(t_pre) * 1e6

    clf = DagSvmClassifier(model=args.model)
    clf_f = DagSvmClassifier(model=args.model)
    model = clf.model
    dag_times: list[float] = []

    def whole(track, times):
        t0 = time.perf_counter()
        clf.classify(track)
        times.append(time.perf_counter() - t0)

    def split(track, times):
        t0 = time.perf_counter()
        x = clf_f.features.update(track)
        t1 = time.perf_counter()
        times.append(t1 - t0)
        if x is not None:
            t1 = time.perf_counter()
            model.dag(model.project(x))
            dag_times.append(time.perf_counter() - t1)

    gc.disable()
    try:
        full, pre_us = timed_pass(whole)
        feats, _ = timed_pass(split)
    finally:
        gc.enable()
    dag_us = np.asarray(dag_times) * 1e6
    skip = len(full) // 20  # the first seconds fill the window
    full, feats, dag_us = full[skip:], feats[skip:], dag_us[skip:]
    print(f"classifier: {model.path} ({model.n_components} principal components + "
          f"{len(model.extra_weights)} extension, "
          f"{sum(len(p.coef) for p in model.pairs)} support vectors in 10 pairs)")
    print(f"flight: 1 {args.type}, {args.rate:g} Hz, {args.duration:g} s, seed {args.seed}")
    print(_summary("classify (features+PCA+DAG+hyst.)", full))
    print(_summary("  of which features", feats))
    print(_summary("  of which PCA + 4 SVMs of the DAG", dag_us))
    print(_summary("preprocess (per sample, reference)", pre_us))
    print(f"target: classify <= 200 µs per update; measured mean {full.mean():.1f} µs, "
          f"p99 {np.percentile(full, 99):.1f} µs")
    return 0
