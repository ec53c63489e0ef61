"""The ``uavmon`` console script: one parser, one module per subcommand.

Each subcommand module exposes ``add_arguments(parser)`` and ``run(args) -> int`` and is
imported only when used. A ``MonitorError`` (bad config, bad file, bad option) prints one
line and exits with code 2; so does an unknown option.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from .errors import ConfigError, InputError, MonitorError

#: name → (module, help). Grouped commands have a second level of names.
COMMANDS: dict[str, tuple[str, str] | dict[str, tuple[str, str]]] = {
    "run": ("monitor.run_cli", "run the monitoring service"),
    "replay": ("monitor.replay", "run the pipeline over recorded logs into a history database"),
    "sim": ("monitor.sim.cli", "simulate a fleet over MAVLink/UDP or into a .tlog"),
    "demo": ("monitor.demo", "simulated fleet + service + live terminal view"),
    "history": ("monitor.history", "list and export flights, states and alerts of a history database"),
    "report": ("monitor.report", "write an HTML report per flight of a history database"),
    "alerts": ("monitor.alerts_cli", "follow the alert stream of a running service (or a database)"),
    "router": ("monitor.router_cli", "a Zenoh router in this process (TLS, auth, ACL configs)"),
    "fence": {"check": ("monitor.fence_cli", "validate a geofence file and print what it holds")},
    "train": {
        "states": ("monitor.train_states", "train the flight-state classifier on simulated flights"),
        "predictors": ("monitor.train_predictors", "train BP networks and calibrate the envelopes"),
    },
    "evaluate": {
        "states": ("monitor.evaluate_states", "score state recognition (paper Table III)"),
        "prediction": ("monitor.evaluate_prediction", "score predictors and envelopes (paper Fig. 8)"),
        "alerts": ("monitor.evaluate_alerts", "score alert lead times on breach / near-miss flights"),
    },
    "bench": {
        "classifier": ("monitor.bench.classifier", "cost of one state-recognition update"),
        "predictor": ("monitor.bench.predictor", "cost of predicting all horizons for one update"),
        "geofence": ("monitor.bench.geofence", "cost of the fence checks of one update"),
        "ingest": ("monitor.bench.ingest", "MAVLink ingest alone (MAVSDK) under a simulated fleet"),
        "service": ("monitor.bench.service", "whole service under a simulated fleet (1-200 vehicles)"),
        "jitter": ("monitor.bench.jitter", "how long this machine stops a busy process (latency floor)"),
    },
}


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)



def _add(sub, name: str, module: str, help_text: str, argv: list[str], depth: int) -> None:
    p = sub.add_parser(name, help=help_text, description=help_text)
    p.set_defaults(_module=module)
    # Import a module only when its command is on the command line (fast --help).
    if len(argv) > depth and argv[depth] == name:
        try:
            mod = importlib.import_module(module)
        except ImportError as e:
            raise ConfigError(f"command {name!r} is not available: {e}") from e
        mod.add_arguments(p)


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    parser = _Parser(prog="uavmon", description="Ground-station safety monitor for drones.")
    parser.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    positional, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == "--log-level":
            skip = True
        elif not a.startswith("-"):
            positional.append(a)
    for name, entry in COMMANDS.items():
        if isinstance(entry, tuple):
            _add(sub, name, *entry, positional, 0)
        else:
            group = sub.add_parser(name, help=f"{name}: " + ", ".join(entry),
                                   description=f"uavmon {name}")
            gsub = group.add_subparsers(dest="subcommand", metavar="WHAT", parser_class=_Parser)
            gsub.required = True
            if positional and positional[0] == name:
                for sname, (module, help_text) in entry.items():
                    _add(gsub, sname, module, help_text, positional, 1)
            else:
                for sname, (module, help_text) in entry.items():
                    gsub.add_parser(sname, help=help_text)
    return parser


def _one_line(error: Exception) -> str:
    return " ".join(str(error).split())


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        parser = build_parser(argv)
        args = parser.parse_args(argv)
        logging.basicConfig(level=getattr(logging, args.log_level.upper()),
                            format="%(asctime)s %(levelname)s %(name)s: %(message)s")
        module = importlib.import_module(args._module)
        return int(module.run(args) or 0)
    except (ConfigError, InputError) as e:
        sys.stderr.write(f"uavmon: error: {_one_line(e)}\n")
        return 2
    except MonitorError as e:
        sys.stderr.write(f"uavmon: error: {_one_line(e)}\n")
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
