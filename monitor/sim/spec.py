"""What a simulation is asked for, and the parameter ranges its vehicles are drawn from.

In: nothing (declarations). Out: ``SensorSpec`` and ``SimSpec`` (frozen, validated by
``validate``), the per-type parameter ranges, and ``draw`` which turns a range into a
value for the ``"train"`` or ``"test"`` parameter set.

Train / test split (issue 3: test flights use "parameter ranges never used in training").
Every range ``(lo, hi)`` below is cut into four equal bands; ``"train"`` draws only from
bands 1 and 3 and ``"test"`` only from bands 2 and 4, so the two sets interleave over the
same physical span and never overlap (e.g. wind 0–10 m/s: train 0–2.5 and 5–7.5 m/s,
test 2.5–5 and 7.5–10 m/s). Per-vehicle parameters and the per-segment draws of the turn
rate and the circle radius are split this way; segment durations, angles and altitude
changes are not (they are mission geometry, not vehicle behaviour).

==========================  =================  ===============  ==========================
parameter                   multicopter        fixed-wing       notes
==========================  =================  ===============  ==========================
cruise speed (m/s)          5–15 (ground)      14–24 (air)
climb rate (m/s)            1.5–4.0            1.5–4.5          climb segments
descent rate (m/s)          1.5–3.0            1.5–4.0          descent segments
lateral accel max (m/s²)    2.5–6.0            —                limits MC turn rate
bank max (deg)              —                  30–45            limits FW turn rate/radius
speed lag τ (s)             0.8–2.0            1.5–4.0          first-order
vertical-speed lag τ (s)    0.4–1.2            0.8–1.6          first-order
turn-rate / bank lag τ (s)  0.2–0.6            0.3–0.9          turn rate (MC), bank (FW)
drag coefficient (1/s)      0.15–0.40          —                MC tilt against airspeed
angle of attack (deg)       —                  2–5              FW pitch above flight path
turn rate (deg/s)           6–29 ∩ feasible    6–29 ∩ feasible  per turn
circle radius (m)           12–80              30–95 ∩ feas.    per circle
wind (m/s)                  0–10               0–10             constant, random direction
gust σ / wind               0.01–0.03          0.01–0.03        + 0.03 m/s floor
==========================  =================  ===============  ==========================

Sensor magnitudes (both types): GPS white noise 0.5–2.0 m (GPS_RAW_INT), 0.1–0.5 m
(GLOBAL_POSITION_INT, the filtered estimate), GPS bias σ 0.3–1.5 m with correlation time
30–300 s, velocity noise 0.03–0.2 m/s, baro noise 0.005–0.03 hPa, baro drift 0.05–0.4 hPa
per √(10 min), attitude noise 0.1–0.6°, gyro noise 0.002–0.02 rad/s, accel noise
0.03–0.3 m/s², glitch jump 15–60 m lasting 0.2–2 s, isolated message loss 0.2–2 %,
multi-second dropouts 0.05–0.3 per minute lasting 1–5 s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import ConfigError
from ..messages import FLIGHT_STATES

VEHICLE_TYPES = ("multicopter", "fixed_wing")
SCENARIOS = ("random", "breach", "nearmiss", "return", "level", "waypoints", "stopgo")
PARAM_SETS = ("train", "test")

#: Zone used by the geofence scenarios when ``SimSpec.zone`` is None (E, N, radius) m.
DEFAULT_ZONE = (400.0, 300.0, 60.0)
#: Seconds after a change of commanded state after which every settled sample meets the
#: state's definition (covers the slowest lag in the ranges above).
SETTLE_S = 5.0
#: Shortest flight a geofence scenario accepts (approach, event, departure).
SCENARIO_MIN_DURATION_S = 90.0


@dataclass(frozen=True)
class SensorSpec:
    """Which sensor errors are switched on (each one seeded and drawn per vehicle)."""

    noise: bool = True          # white noise on every channel
    gps_bias: bool = True       # GPS random-walk (Gauss-Markov) position bias
    glitches: bool = True       # GPS jumps of tens of metres lasting 0.2–2 s
    dropouts: bool = True       # isolated lost messages and 1–5 s silences
    baro_drift: bool = True     # slow barometer drift (also in the fused altitude)
    wind: bool = True           # wind and gusts (off: still air)
    glitch_rate_per_min: float = 0.5
    #: Radio buffering: record times lag up to this many seconds now and then (0: off).
    link_delay_s: float = 0.0


@dataclass(frozen=True)
class SimSpec:
    """A fleet simulation. Vehicle k (0-based) has system id ``sysid_base + k``.

    Faults for robustness tests: ``outage``, ``gps_no_fix`` and ``reboot_s`` apply to the
    first vehicle; ``zero_velocity``, ``bad_field_rate`` (NaN / out-of-range fields),
    ``frame_damage_rate`` (bad CRC, cut short, garbage), ``duplicate_rate`` and
    ``companion`` (heartbeats from component 68 of the same system id) to all.
    """

    vehicles: int = 3
    seed: int = 0
    duration_s: float = 300.0
    rate_hz: float = 10.0                  # position/attitude/pressure/imu rate
    vehicle_types: tuple[str, ...] = ("multicopter", "fixed_wing")   # cycled per vehicle
    sensors: SensorSpec = field(default_factory=SensorSpec)
    scenario: str = "random"               # random | breach | nearmiss | return | level | waypoints
    zone: tuple[float, float, float] | None = None   # (centre_e_m, centre_n_m, radius_m)
    home: tuple[float, float, float] = (47.397742, 8.545594, 488.0)  # lat, lon, alt AMSL
    start_unix_s: float = 1.7e9            # UNIX time of the flight start in tlogs
    sysid_base: int = 1
    outage: tuple[float, float] | None = None   # (start_s, duration_s), first vehicle
    zero_velocity: bool = False
    bad_field_rate: float = 0.0
    companion: bool = False
    param_ranges: str = "train"            # "train" | "test": disjoint parameter ranges
    gps_no_fix: tuple[float, float] | None = None  # (start_s, duration_s), first vehicle
    reboot_s: float | None = None          # first vehicle's autopilot reboots at this time
    frame_damage_rate: float = 0.0         # fraction of frames with a bad CRC, cut or garbage
    duplicate_rate: float = 0.0            # fraction of frames delivered twice


def validate(spec: SimSpec) -> SimSpec:
    """Return ``spec`` unchanged, or raise ``ConfigError`` naming the first bad field."""
    def bad(msg: str) -> None:
        raise ConfigError(f"sim: {msg}")

    if not isinstance(spec.vehicles, int) or not 1 <= spec.vehicles <= 1000:
        bad(f"vehicles must be an integer 1..1000, got {spec.vehicles!r}")
    if not isinstance(spec.seed, int) or spec.seed < 0:
        bad(f"seed must be a non-negative integer, got {spec.seed!r}")
    if not (isinstance(spec.duration_s, (int, float)) and math.isfinite(spec.duration_s)
            and 1.0 <= spec.duration_s <= 48 * 3600):
        bad(f"duration must be 1 s .. 48 h, got {spec.duration_s!r}")
    if not (math.isfinite(spec.rate_hz) and 0.2 <= spec.rate_hz <= 50.0):
        bad(f"rate must be 0.2..50 Hz, got {spec.rate_hz!r}")
    if not spec.vehicle_types:
        bad("vehicle types must not be empty")
    for t in spec.vehicle_types:
        if t not in VEHICLE_TYPES:
            bad(f"unknown vehicle type {t!r} (known: {', '.join(VEHICLE_TYPES)})")
    if spec.scenario not in SCENARIOS:
        bad(f"unknown scenario {spec.scenario!r} (known: {', '.join(SCENARIOS)})")
    if spec.zone is not None:
        if len(spec.zone) != 3 or not all(math.isfinite(v) for v in spec.zone):
            bad(f"zone must be (east_m, north_m, radius_m), got {spec.zone!r}")
        if not 5.0 <= spec.zone[2] <= 2000.0:
            bad(f"zone radius must be 5..2000 m, got {spec.zone[2]!r}")
        if math.hypot(spec.zone[0], spec.zone[1]) > 5000.0:
            bad("zone centre must lie within 5 km of home")
    if spec.scenario in ("breach", "nearmiss", "return") \
            and spec.duration_s < SCENARIO_MIN_DURATION_S:
        bad(f"scenario {spec.scenario} needs a duration of at least "
            f"{SCENARIO_MIN_DURATION_S:g} s, got {spec.duration_s:g}")
    lat, lon, alt = spec.home
    if not (-85.0 <= lat <= 85.0 and -180.0 <= lon <= 180.0 and -400.0 <= alt <= 9000.0):
        bad(f"home must be (lat -85..85, lon -180..180, alt -400..9000 m), got {spec.home!r}")
    if not (math.isfinite(spec.start_unix_s) and 0.0 <= spec.start_unix_s < 4.0e9):
        bad(f"start time must be a UNIX time, got {spec.start_unix_s!r}")
    if not (isinstance(spec.sysid_base, int) and 1 <= spec.sysid_base
            and spec.sysid_base + spec.vehicles - 1 <= 255):
        bad(f"system ids {spec.sysid_base}..{spec.sysid_base + spec.vehicles - 1} "
            "must lie in 1..255")
    for name in ("outage", "gps_no_fix"):
        window = getattr(spec, name)
        if window is not None:
            if len(window) != 2 or not all(math.isfinite(v) for v in window) \
                    or window[0] < 0 or window[1] <= 0:
                bad(f"{name} must be (start_s >= 0, duration_s > 0), got {window!r}")
    for name in ("bad_field_rate", "frame_damage_rate", "duplicate_rate"):
        value = getattr(spec, name)
        if not (isinstance(value, (int, float)) and 0.0 <= value <= 1.0):
            bad(f"{name.replace('_', ' ')} must be 0..1, got {value!r}")
    if spec.reboot_s is not None and not (math.isfinite(spec.reboot_s)
                                          and 0.0 < spec.reboot_s < spec.duration_s):
        bad(f"reboot time must lie within the flight, got {spec.reboot_s!r}")
    if spec.param_ranges not in PARAM_SETS:
        bad(f"param ranges must be train or test, got {spec.param_ranges!r}")
    if not (0.0 <= spec.sensors.glitch_rate_per_min <= 60.0):
        bad(f"glitch rate must be 0..60 per minute, got {spec.sensors.glitch_rate_per_min!r}")
    if not (0.0 <= spec.sensors.link_delay_s <= 30.0):
        bad(f"link delay must be 0..30 s, got {spec.sensors.link_delay_s!r}")
    return spec


def draw(rng: np.random.Generator, lo: float, hi: float, split: str) -> float:
    """A value in [lo, hi) from the ``split``'s interleaved bands (see module docstring)."""
    u = rng.random()
    half = int(u * 2.0)               # which of the set's two bands
    frac = u * 2.0 - half
    band = 2 * half + (0 if split == "train" else 1)
    return lo + (hi - lo) * (band + frac) / 4.0


def split_of(value: float, lo: float, hi: float) -> str:
    """Which parameter set a value of range (lo, hi) belongs to (for tests and audits)."""
    band = min(3, max(0, int((value - lo) / (hi - lo) * 4.0)))
    return "train" if band % 2 == 0 else "test"


@dataclass(frozen=True)
class VehicleParams:
    """One vehicle's behaviour and sensor magnitudes, drawn once per flight."""

    vehicle_type: str
    autopilot: str                 # "px4" | "ardupilot"
    cruise_speed_m_s: float        # ground speed (MC) or airspeed (FW)
    climb_rate_m_s: float
    descent_rate_m_s: float
    lat_accel_max_m_s2: float      # MC only
    bank_max_rad: float            # FW only
    tau_speed_s: float
    tau_vz_s: float
    tau_turn_s: float              # turn-rate lag (MC) or bank lag (FW)
    drag_per_s: float              # MC only
    alpha_rad: float               # FW only
    wind_en_m_s: tuple[float, float]
    gust_sigma_m_s: float
    gps_white_m: float
    gpi_white_m: float
    gps_bias_sigma_m: float
    gps_bias_tau_s: float
    vel_noise_m_s: float
    baro_noise_hpa: float
    baro_drift_hpa: float          # σ after 10 min
    att_noise_rad: float
    gyro_noise_rad_s: float
    acc_noise_m_s2: float
    glitch_rate_per_min: float
    drop_prob: float
    burst_rate_per_min: float
    qnh_hpa: float
    temperature_c: float
    boot_offset_s: float
    min_alt_m: float
    max_alt_m: float
    max_home_m: float


#: Parameter ranges by type (see the module docstring's table).
RANGES = {
    "multicopter": dict(cruise=(5.0, 15.0), climb=(1.5, 4.0), descent=(1.5, 3.0),
                        lat_accel=(2.5, 6.0), tau_speed=(0.8, 2.0), tau_vz=(0.4, 1.2),
                        tau_turn=(0.2, 0.6), drag=(0.15, 0.40), radius=(12.0, 80.0)),
    "fixed_wing": dict(cruise=(14.0, 24.0), climb=(1.5, 4.5), descent=(1.5, 4.0),
                       bank_max_deg=(30.0, 45.0), tau_speed=(1.5, 4.0), tau_vz=(0.8, 1.6),
                       tau_turn=(0.3, 0.9), alpha_deg=(2.0, 5.0), radius=(30.0, 95.0)),
}
TURN_RATE_DEG_S = (6.0, 29.0)
WIND_M_S = (0.0, 10.0)
GUST_RATIO = (0.01, 0.03)
SENSOR_RANGES = dict(
    gps_white=(0.5, 2.0), gpi_white=(0.1, 0.5), gps_bias_sigma=(0.3, 1.5),
    gps_bias_tau=(30.0, 300.0), vel_noise=(0.03, 0.2), baro_noise=(0.005, 0.03),
    baro_drift=(0.05, 0.4), att_noise_deg=(0.1, 0.6), gyro_noise=(0.002, 0.02),
    acc_noise=(0.03, 0.3), glitch_factor=(0.5, 1.5), drop_prob=(0.002, 0.02),
    burst_rate=(0.05, 0.3),
)


def draw_vehicle(rng: np.random.Generator, vehicle_type: str, split: str,
                 sensors: SensorSpec) -> VehicleParams:
    """Draw one vehicle's parameters; the number of draws never depends on switches."""
    r = RANGES[vehicle_type]
    d = lambda key, table=r: draw(rng, *table[key], split)  # noqa: E731
    mc = vehicle_type == "multicopter"
    cruise, climb, descent = d("cruise"), d("climb"), d("descent")
    lat_accel = d("lat_accel") if mc else 0.0
    bank = math.radians(d("bank_max_deg")) if not mc else 0.0
    tau_speed, tau_vz, tau_turn = d("tau_speed"), d("tau_vz"), d("tau_turn")
    drag = d("drag") if mc else 0.0
    alpha = math.radians(d("alpha_deg")) if not mc else 0.0
    wind = draw(rng, *WIND_M_S, split)
    wind_dir = rng.uniform(0.0, 2.0 * math.pi)
    gust_ratio = draw(rng, *GUST_RATIO, split)
    s = {k: draw(rng, *v, split) for k, v in SENSOR_RANGES.items()}
    autopilot = "px4" if rng.random() < 0.5 else "ardupilot"
    qnh = rng.uniform(995.0, 1030.0)
    temperature = rng.uniform(5.0, 30.0)
    boot_offset = rng.uniform(5.0, 120.0)
    if not sensors.wind:
        wind = 0.0
    wind_en = (wind * math.sin(wind_dir), wind * math.cos(wind_dir))
    return VehicleParams(
        vehicle_type=vehicle_type, autopilot=autopilot, cruise_speed_m_s=cruise,
        climb_rate_m_s=climb, descent_rate_m_s=descent, lat_accel_max_m_s2=lat_accel,
        bank_max_rad=bank, tau_speed_s=tau_speed, tau_vz_s=tau_vz, tau_turn_s=tau_turn,
        drag_per_s=drag, alpha_rad=alpha, wind_en_m_s=wind_en,
        gust_sigma_m_s=(gust_ratio * wind + 0.03) if sensors.wind else 0.0,
        gps_white_m=s["gps_white"], gpi_white_m=s["gpi_white"],
        gps_bias_sigma_m=s["gps_bias_sigma"], gps_bias_tau_s=s["gps_bias_tau"],
        vel_noise_m_s=s["vel_noise"], baro_noise_hpa=s["baro_noise"],
        baro_drift_hpa=s["baro_drift"], att_noise_rad=math.radians(s["att_noise_deg"]),
        gyro_noise_rad_s=s["gyro_noise"], acc_noise_m_s2=s["acc_noise"],
        glitch_rate_per_min=sensors.glitch_rate_per_min * s["glitch_factor"],
        drop_prob=s["drop_prob"], burst_rate_per_min=s["burst_rate"],
        qnh_hpa=qnh, temperature_c=temperature, boot_offset_s=boot_offset,
        min_alt_m=30.0 if mc else 60.0, max_alt_m=120.0 if mc else 300.0,
        max_home_m=1200.0 if mc else 2000.0,
    )


STATE_CODE = {s: i for i, s in enumerate(FLIGHT_STATES)}
