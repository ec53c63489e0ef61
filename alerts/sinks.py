"""Alert sinks: where raised, updated and cleared alerts go (``uavmon.sinks`` plugins).

In: ``Alert`` messages from ``alerts.rules.GeofenceMonitor`` (through the service). Out:
the bus (``ZenohSink``: ``{prefix}/vehicle/{id}/alert``, published by the service's bus
reliably with congestion control BLOCK and high priority), the history store
(``DatabaseSink``: the ``alerts`` table, upserted by alert id, ``cleared_t`` set on a
clear) and the service log (``LogSink``). Each factory is called once as
``Sink(context: SinkContext, **options)``; ``emit`` never blocks and never raises: a
failed delivery is counted in ``failures`` and logged once per sink.
"""

from __future__ import annotations

import logging
import math

from monitor.messages import Alert, encode
from monitor.protocols import SinkContext

_WARN_LEVELS = ("warning", "breach")


class _Sink:
    def __init__(self, context: SinkContext):
        self.context = context
        self.logger = context.logger or logging.getLogger("uavmon.alerts")
        self.emitted = 0
        self.failures = 0

    def _failed(self, alert: Alert, error: Exception) -> None:
        self.failures += 1
        if self.failures == 1 or self.failures % 1000 == 0:
            self.logger.error("%s: alert %s not delivered (%d failures so far): %s",
                              type(self).__name__, alert.id, self.failures, error)


class ZenohSink(_Sink):
    """Publishes each alert as JSON on ``{prefix}/vehicle/{id}/alert``."""

    def __init__(self, context: SinkContext):
        super().__init__(context)

    def emit(self, alert: Alert) -> None:
        if self.context.publish is None:
            return
        try:
            self.context.publish("alert", encode(alert), alert.vehicle_id)
            self.emitted += 1
        except Exception as e:  # a sink must never stop the pipeline
            self._failed(alert, e)


class DatabaseSink(_Sink):
    """Hands each alert to the history store (``store.add_alert``: upsert by id)."""

    def __init__(self, context: SinkContext):
        super().__init__(context)

    def emit(self, alert: Alert) -> None:
        store = self.context.store
        if store is None:
            return
        try:
            store.add_alert(alert)
            self.emitted += 1
        except Exception as e:
            self._failed(alert, e)


def format_alert(alert: Alert) -> str:
    """One log line: level, vehicle, fence, the human message and the alert id."""
    extra = []
    if math.isfinite(alert.time_to_breach_s) and alert.level in ("advisory", "warning"):
        extra.append(f"ttb={alert.time_to_breach_s:.1f}s")
    if math.isfinite(alert.distance_m):
        extra.append(f"d={alert.distance_m:.1f}m")
    if alert.breach_type:
        extra.append(f"breach_type={alert.breach_type}")
    extra.append(f"breaches={alert.breach_count}")
    return f"alert {alert.level} vehicle={alert.vehicle_id} fence={alert.fence!r}: {alert.message} " \
           f"[{' '.join(extra)}] id={alert.id}"


class LogSink(_Sink):
    """One line per alert on the service logger: WARNING for warning and breach, else INFO."""

    def __init__(self, context: SinkContext, level: str = ""):
        super().__init__(context)
        #: Optional floor: "warning" logs only warning and breach (clears of those too).
        self.min_level = level

    def emit(self, alert: Alert) -> None:
        if self.min_level == "warning" and alert.level == "advisory":
            return
        try:
            severity = logging.WARNING if alert.level in _WARN_LEVELS else logging.INFO
            self.logger.log(severity, "%s", format_alert(alert))
            self.emitted += 1
        except Exception as e:
            self._failed(alert, e)


__all__ = ["ZenohSink", "DatabaseSink", "LogSink", "format_alert"]
