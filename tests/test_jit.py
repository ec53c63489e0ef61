"""The compiled numeric core (``monitor.jit``): warmed before a service serves anyone."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

from .conftest import ROOT

PROBE = textwrap.dedent("""
    import json, sys
    from numba.core.registry import CPUDispatcher
    from monitor import config
    from monitor.convert import samples_from_mavlink
    from monitor.pipeline import VehiclePipeline, warm_up
    from monitor.sim import SimSpec, simulate

    def signatures():  # of every kernel of the project's modules loaded so far
        return {f"{name}.{attr}": len(d.signatures)
                for name, m in list(sys.modules.items()) if name.split(".")[0] in ("monitor", "plugins", "alerts")
                for attr, d in vars(m).items() if isinstance(d, CPUDispatcher)}

    cfg = config.load(None)
    warm_up(cfg)
    before = signatures()
    for seed, rate, zero in ((1, 10, False), (2, 1, True), (3, 4, True)):
        messages, _ = simulate(SimSpec(vehicles=2, seed=seed, duration_s=80, rate_hz=rate, zero_velocity=zero,
                                       param_ranges="test"))
        pipes = {}
        for s in samples_from_mavlink(messages):
            pipes.setdefault(s.vehicle_id, VehiclePipeline(s.vehicle_id, cfg)).process(s)
    print(json.dumps({"before": before, "after": signatures()}))
""")


def test_warm_up_leaves_nothing_to_compile_for_a_flight():
    """After ``warm_up`` no vehicle update waits on the compiler: simulated flights of both
    airframes at 10, 4 and 1 Hz, with and without reported velocity, add no new
    specialisation to any kernel (a fresh process, so other tests' compilations do not count)."""
    run = subprocess.run([sys.executable, "-c", PROBE], cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert run.returncode == 0, run.stderr[-2000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    for kernel in ("plugins.kinematics._kinematics", "plugins.state_aware._orbit", "monitor.envelope._score_matured",
                   "monitor.preprocess._advance", "monitor.features._window_features", "plugins.dagsvm._rbf_decision"):
        assert out["before"][kernel] >= 1, kernel
    assert out["after"] == out["before"]
