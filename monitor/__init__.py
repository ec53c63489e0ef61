"""uavmon: a ground-station safety monitor for drones.

The numeric core (``preprocess``, ``features``, ``track``, ``geo``, the predictor and
classifier plugins, ``alerts.fences``) imports numpy / scikit-learn only. The adapters
(``ingest`` for MAVSDK, ``bus`` for Zenoh, ``store`` for SQLite, ``service`` for asyncio)
are thin and convert at the boundary into the frozen messages of ``monitor.messages``.
"""

__version__ = "0.1.0"
