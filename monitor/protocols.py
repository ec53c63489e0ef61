"""One Protocol per swappable role, each with one verb.

Plugins are found through entry points (``monitor.registry``); each entry point names a
factory called once per vehicle with the options of its config section, so a plugin
may keep per-vehicle state in ``self`` and share loaded model arrays at module level.

=================  =======================  ==================================================
entry-point group  role                     verb
=================  =======================  ==================================================
(pipeline stage)       ``Preprocessor``      ``update(sample, frame, track) -> int`` rows added
uavmon.classifiers    ``Classifier``        ``classify(track) -> (state, confidence)``
uavmon.predictors     ``Predictor``         ``predict(track, state, horizons_s) -> PredictedPath``
uavmon.sinks          ``AlertSink``         ``emit(alert)`` (factory takes a SinkContext first)
uavmon.sources        ``LogSource``         ``read(path, report) -> Iterator[TelemetrySample]``
=================  =======================  ==================================================
"""

from __future__ import annotations

from dataclasses import dataclass
import logging
from typing import Any, Callable, Iterator, Protocol, runtime_checkable

import numpy as np

from .geo import LocalFrame
from .messages import Alert, TelemetrySample
from .track import Track


@dataclass(slots=True)
class PredictedPath:
    """Predicted centres on the local frame and their raw (uncalibrated) radii.

    ``centres_enu_m`` is (H, 3) at ``horizons_s`` (H,) after the newest track row;
    ``sigma_m`` (H,) is the predictor's own spread (formula (16)/(17) for the Adams model,
    residual-based for others), which the envelope stage turns into a calibrated radius.
    """

    horizons_s: np.ndarray
    centres_enu_m: np.ndarray
    sigma_m: np.ndarray


@runtime_checkable
class Preprocessor(Protocol):
    def update(self, sample: TelemetrySample, frame: LocalFrame, track: Track) -> int:
        """Clean one sample into ``track``; return the number of rows appended.

        Raises ``TelemetryRejected`` for a sample that is refused (counted by the caller).
        """


@runtime_checkable
class Classifier(Protocol):
    def classify(self, track: Track) -> tuple[str, float]:
        """The flight state of the newest row of ``track`` and a confidence in [0, 1]."""


@runtime_checkable
class Predictor(Protocol):
    name: str

    def predict(self, track: Track, state: str, horizons_s: np.ndarray) -> PredictedPath:
        """Positions at the newest row's time + ``horizons_s``, from rows up to it only."""


@dataclass(frozen=True, slots=True)
class SinkContext:
    """What an alert sink may use: the bus, the history store, the service logger.

    ``publish(key_suffix, payload, vehicle_id)`` puts ``payload`` (bytes) reliably on
    ``{prefix}/vehicle/{vehicle_id}/{key_suffix}``; ``store`` is the history writer
    (``None`` when the service runs without a database).
    """

    publish: Callable[[str, bytes, int], None] | None
    store: Any
    logger: logging.Logger


@runtime_checkable
class AlertSink(Protocol):
    def emit(self, alert: Alert) -> None:
        """Deliver one alert (raise, update, escalation or clear). Must not block."""


@runtime_checkable
class LogSource(Protocol):
    def read(self, path: str, report: dict[str, int]) -> Iterator[TelemetrySample]:
        """Telemetry samples of a log, vehicle time placed on UNIX time, in time order.

        Counts what it skipped, by reason, into ``report``; raises ``LogFormatError``
        after yielding what was readable before any damage. A source may set
        ``position_sigma_m`` (by its first sample), a dict by vehicle id of the radial RMS
        error of its positions that the positions themselves cannot show, where it is not a
        GNSS receiver's (``monitor.envelope.GNSS_SIGMA_M``); motion capture is 0.
        """
