"""Geofences and alerts (issue 5).

``alerts.fences``  fence files in, validated ``Fence`` records and their projection on a
                   vehicle's local frame (``Scene``: vectorised clearance) out.
``alerts.rules``   one vehicle's updates in (position, predicted path, envelope radii), the
                   alerts it raises, updates, escalates and clears out (``GeofenceMonitor``).
``alerts.sinks``   alerts in, delivered to the bus, the history store and the log (plugins of
                   the ``uavmon.sinks`` entry-point group).

``fences`` and ``rules`` are part of the pure numeric core: numpy and shapely only.
"""
