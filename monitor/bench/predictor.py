"""``uavmon bench predictor``: the cost of predicting all horizons for one vehicle update.

In: one simulated vehicle (seeded, ``--rate`` Hz, ``--duration`` s, multicopter or
fixed-wing) run through the service's preprocessing and classifier (``VehiclePipeline``).
At every update the predictor under test (``--predictor``, default ``default``) is asked
for the 20 horizons 0.5 … 10 s on the pipeline's track, and the envelope computes the
calibrated radii and the circle normals: the same three calls the pipeline makes. Out:
wall time per update of those calls, mean / median / p99 in µs over ``--repeat`` passes of
the same flight (``--all``: every predictor variant of ``uavmon evaluate prediction``;
``--pipeline``: the whole update, ``VehiclePipeline.process`` and encoding its three
messages), and the mean and p99 of each update's fastest pass: the passes compute the same
numbers, so that column leaves out what the machine, not the code, added to a call
(preemption; on a VM, stolen time: see ``uavmon bench jitter``).

A benchmark, not a test: it prints figures and never fails on them (target ≤ 1 ms).
"""

from __future__ import annotations

import argparse
import gc
import time

import numpy as np


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--predictor", default="default", help="predictor plugin (default: default)")
    p.add_argument("--all", action="store_true", help="every variant of `uavmon evaluate prediction`")
    p.add_argument("--rate", type=float, default=10.0, help="telemetry rate, Hz (default 10)")
    p.add_argument("--duration", type=float, default=120.0, help="simulated seconds (default 120)")
    p.add_argument("--type", default="fixed_wing", choices=["multicopter", "fixed_wing"])
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--repeat", type=int, default=3, metavar="N", help="passes of the flight (default 3)")
    p.add_argument("--pipeline", action="store_true",
                   help="time the whole update instead: VehiclePipeline.process (preprocessing, "
                        "recognition, the config's predictor, envelope, fences) and encoding its three messages")
    p.add_argument("--fleet", type=int, default=0, metavar="N",
                   help="with --pipeline: N vehicles, their updates in time order (CPU time per update)")
    p.add_argument("--batch", type=int, default=1, metavar="B",
                   help="with --fleet: updates per process_batch call (default 1)")


def _measure_fleet(samples, cfg, batch: int) -> float:
    """CPU µs per update of a fleet's samples (time order), ``batch`` at a time."""
    from monitor.pipeline import VehiclePipeline, fleet_factor, process_batch

    pipes = {}
    fleet = fleet_factor(cfg)
    for s in samples:
        if s.vehicle_id not in pipes:
            pipes[s.vehicle_id] = VehiclePipeline(s.vehicle_id, cfg, fleet=fleet)
    warm = len(samples) // 4  # the tracks fill, the filters start: not steady state
    for s in samples[:warm]:
        pipes[s.vehicle_id].process(s)
    spent, i, n = 0.0, warm, 0
    gc.disable()
    try:
        while i < len(samples):
            chunk, seen = [], set()
            while i < len(samples) and len(chunk) < batch and samples[i].vehicle_id not in seen:
                seen.add(samples[i].vehicle_id)
                chunk.append((pipes[samples[i].vehicle_id], samples[i]))
                i += 1
            t0 = time.thread_time()
            process_batch(chunk)
            spent += time.thread_time() - t0
            n += len(chunk)
    finally:
        gc.enable()
    return 1e6 * spent / n


def _measure_pipeline(samples, cfg) -> np.ndarray:
    from monitor.messages import encode
    from monitor.pipeline import VehiclePipeline, fleet_factor

    pipe = VehiclePipeline(samples[0].vehicle_id, cfg, fleet=fleet_factor(cfg))
    times = []
    gc.disable()
    try:
        for s in samples:
            t0 = time.perf_counter()
            res = pipe.process(s)
            if res is None:
                continue
            encode(res.clean), encode(res.state)
            if res.prediction is not None:
                encode(res.prediction)
            times.append(time.perf_counter() - t0)
    finally:
        gc.enable()
    return np.asarray(times[len(times) // 10:]) * 1e6


def _measure(samples, factory, envelope_name: str, cfg) -> np.ndarray:
    from monitor.envelope import Envelope
    from monitor.pipeline import VehiclePipeline, fleet_factor

    pipe = VehiclePipeline(samples[0].vehicle_id, cfg)
    predictor = factory()
    envelope = Envelope.load(envelope_name, cfg.pipeline.probability, fleet=fleet_factor(cfg))
    hs = np.asarray(cfg.pipeline.horizons_s, dtype=float)
    times = []
    gc.disable()
    try:
        for s in samples:
            res = pipe.process(s)
            if res is None:
                continue
            state = res.state.state
            t0 = time.perf_counter()
            path = predictor.predict(pipe.track, state, hs)
            envelope.radii(path, state, pipe.track, res.state.confidence)
            envelope.normals(pipe.track, path)
            times.append(time.perf_counter() - t0)
    finally:
        gc.enable()
    # The first seconds fill the track (and the Kalman filters start): not steady state.
    return np.asarray(times[len(times) // 10:]) * 1e6


def run(args: argparse.Namespace) -> int:
    from monitor import config as config_mod
    from monitor import registry
    from monitor.convert import samples_from_mavlink
    from monitor.errors import ConfigError
    from monitor.evaluate_prediction import VARIANTS
    from monitor.sim import SimSpec, simulate

    if not 1.0 <= args.rate <= 10.0 or args.duration < 20 or args.repeat < 1:
        raise ConfigError("--rate must be 1..10 Hz, --duration >= 20 s and --repeat >= 1")
    if args.fleet:
        if not args.pipeline or args.fleet < 1 or args.batch < 1:
            raise ConfigError("--fleet N needs --pipeline, N >= 1 and --batch >= 1")
        messages, _ = simulate(SimSpec(vehicles=args.fleet, seed=args.seed, duration_s=args.duration,
                                       rate_hz=args.rate))
        samples = sorted(samples_from_mavlink(messages), key=lambda s: s.t_s)
        config = config_mod.load(None)
        us = [_measure_fleet(samples, config, args.batch) for _ in range(args.repeat)]
        print(f"{args.fleet} vehicles, {len(samples)} samples at {args.rate:g} Hz, batches of {args.batch}: "
              f"{np.mean(us):.0f} µs CPU per update (passes {', '.join(f'{u:.0f}' for u in us)})")
        return 0
    messages, _ = simulate(SimSpec(vehicles=1, seed=args.seed, duration_s=args.duration, rate_hz=args.rate,
                                   vehicle_types=(args.type,)))
    samples = list(samples_from_mavlink(messages))
    cfg = config_mod.replace(config_mod.load(None), pipeline={"predictor": "constant_velocity"})
    if args.all:
        cases = [(v, ep, opts) for v, (ep, opts) in VARIANTS.items()]
    else:
        registry.load("uavmon.predictors", args.predictor)  # ConfigError for an unknown name
        cases = [(args.predictor, args.predictor, {})]
    what = ("the whole update (process + three messages)" if args.pipeline
            else "predict + envelope radii + normals")
    print(f"{len(samples)} samples, {args.rate:g} Hz {args.type}, 20 horizons (0.5 … 10 s), "
          f"{what} per update, {args.repeat} pass(es):")
    print(f"{'predictor':<22}{'updates':>8}{'mean µs':>10}{'median':>9}{'p99':>9}"
          f"{'fastest pass: mean':>20}{'p99':>7}")
    if args.pipeline:
        config = config_mod.load(None)
        cases = [(config.pipeline.predictor, None, None)]
    for name, ep, opts in cases:
        if args.pipeline:
            _print_row(name, np.stack([_measure_pipeline(samples, config) for _ in range(args.repeat)]))
            continue
        factory = (lambda ep=ep, opts=opts: registry.create("uavmon.predictors", ep, dict(opts)))
        probe = factory()
        env_name = name if name in VARIANTS else getattr(probe, "name", name)
        _print_row(name, np.stack([_measure(samples, factory, env_name, cfg) for _ in range(args.repeat)]))
    return 0


def _print_row(name: str, us: np.ndarray) -> None:
    """One table row of (passes, updates) timings in µs."""
    best = us.min(axis=0)
    print(f"{name:<22}{us.shape[1]:8d}{us.mean():10.0f}{np.median(us):9.0f}{np.percentile(us, 99):9.0f}"
          f"{best.mean():20.0f}{np.percentile(best, 99):7.0f}")
