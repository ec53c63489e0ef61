"""The MAVSDK adapter: MAVLink links in, one bounded inbox per vehicle out.

In: the ``--mavlink`` links (``udpin://HOST:PORT``, ``udp://`` likewise, ``tcp://HOST:PORT``
as a client, ``serial://DEVICE:BAUD``). Out: ``(received_t_s, component_id, message name,
fields JSON)`` items in each system's ``Inbox``, from MAVSDK's MavlinkDirect plugin.

**Passive by default.** The service opens its own receive-only sockets and hands the bytes
to one ``Mavsdk`` instance through a ``raw://`` connection (``pass_received_raw_bytes``).
What MAVSDK would send (GCS heartbeats as system 245, pings, stream-rate requests) reaches
only ``_on_outgoing``, which counts and drops it: nothing ever goes back to a vehicle.
With ``service.active = true`` MAVSDK owns the links itself and talks as a ground station.

Before MAVSDK sees a byte, ``monitor.frames`` splits it into frames so that the allow-list
is kept, the number of tracked system ids is bounded (a burst from hundreds of unknown ids
is counted, not tracked), and two sources claiming one system id are noticed and reported;
only the messages the taps read go on to MAVSDK (``FED_MESSAGE_IDS``).
MAVSDK reports a new system only at a heartbeat, and a tap can subscribe to its messages only
after that: a new system's frames wait (``HELD_FRAMES`` at most) until its tap exists, and then
go to MAVSDK again from the first, so that its first messages are not lost.

Each link is read by its own thread, so MAVSDK keeps being fed while the event loop is busy.
A UDP link with dense traffic (a fleet: over ``DENSE_DATAGRAMS_S``) is handed over in gulps:
what arrives within ``HOLD_S`` of the last hand-over waits until ``HOLD_S`` after it, so that
each of the threads a datagram wakes serves several. Every message is stamped with the time its
bytes were read, before that wait: the reader puts ``(message name, time)`` on its system's queue
as it hands a frame to MAVSDK, and the tap's callback takes them in order.
MAVSDK callbacks only append to an ``Inbox`` (a bounded deque: full means counted drops) and,
when the consumer sleeps, wake it with ``loop.call_soon_threadsafe``.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import math
import os
import re
import select
import socket
import threading
import time
from dataclasses import dataclass
from typing import Callable, NamedTuple
from urllib.parse import urlparse

from pymavlink.dialects.v20 import common as mavlink2

from .config import ServiceConfig
from .convert import LOCAL_MESSAGES, MESSAGES
from .errors import ConfigError, ServiceError
from .frames import crc_ok, split_frames

log = logging.getLogger("uavmon.ingest")

#: A second source may take over a system id once its first source is silent this long.
SOURCE_HANDOVER_S = 3.0
READ_TIMEOUT_S = 0.2
#: A UDP link with dense traffic is handed to MAVSDK at most this often (see ``_udp_reader``).
HOLD_S = 0.010
#: Dense: more datagrams a second than this (25 vehicles at 10 Hz), counted over ``RATE_WINDOW_S``.
#: Below it the hold saves no CPU worth its latency, and a datagram goes to MAVSDK at once.
DENSE_DATAGRAMS_S = 250.0
RATE_WINDOW_S = 0.5
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)  # Linux
#: Distinct unknown system ids remembered for the report (beyond: counted only).
MAX_UNKNOWN_IDS_REPORTED = 64
#: Frames of a new system kept until its tap exists (beyond: the oldest dropped, counted).
HELD_FRAMES = 256
#: Stamps kept per system for messages MAVSDK has not delivered yet (beyond: the oldest go).
STAMPS_KEPT = 1024
_MESSAGE_IDS = {cls.msgname: cls.id for cls in mavlink2.mavlink_map.values()
                if cls.msgname in MESSAGES + LOCAL_MESSAGES}
#: The message ids MAVSDK is given: what the taps read, HEARTBEAT (which makes MAVSDK
#: report a system) among them. A vehicle's other traffic (an autopilot streams some thirty
#: kinds over a telemetry radio) is counted in ``frames_unused`` and would cost MAVSDK's
#: parsing for nothing.
FED_MESSAGE_IDS = frozenset(_MESSAGE_IDS.values())


@dataclass(frozen=True)
class Link:
    scheme: str  # udp | tcp | serial
    host: str
    port: int
    device: str = ""
    baud: int = 0

    @classmethod
    def parse(cls, url: str) -> "Link":
        u = urlparse(url)
        try:
            if u.scheme in ("udpin", "udp"):
                return cls("udp", u.hostname or "0.0.0.0", int(u.port))
            if u.scheme in ("tcp", "tcpout"):
                return cls("tcp", u.hostname or "127.0.0.1", int(u.port))
            if u.scheme == "serial":
                dev, _, baud = (u.netloc + u.path).rpartition(":")
                return cls("serial", "", 0, device=dev, baud=int(baud or 57600))
        except (TypeError, ValueError):
            pass
        raise ConfigError(f"--mavlink: cannot use {url!r} (udpin://HOST:PORT, tcp://HOST:PORT "
                          f"or serial://DEVICE:BAUD)")


class Inbox:
    """Bounded hand-over from MAVSDK's callback thread to the event loop.

    Items are ``(received_t_s, component_id, message name, fields JSON)``. A consumer either
    awaits ``drain()`` or, with ``on_ready``, is called on the loop (with the inbox) when
    the inbox stops being empty and takes its items with ``take()``."""

    def __init__(self, loop: asyncio.AbstractEventLoop, maxlen: int,
                 on_ready: Callable[["Inbox"], None] | None = None):
        self._loop = loop
        self._items: collections.deque = collections.deque()
        self._maxlen = maxlen
        self._event = asyncio.Event()
        self._on_ready = on_ready
        self._waiting = on_ready is not None  # whether the consumer waits to be told
        self.dropped = 0
        self.received = 0
        self.last_offer_s = 0.0  # wall time of the newest item offered (liveness)

    def offer(self, item, in_loop: bool = False) -> None:
        """Any thread (``in_loop``: the event loop's own). Never blocks: a full inbox drops
        its *oldest* item and counts it, so that a consumer that falls behind sees fresh
        data, not a growing backlog."""
        self.received += 1
        self.last_offer_s = item[0]
        if len(self._items) >= self._maxlen:
            self.dropped += 1
            try:
                self._items.popleft()
            except IndexError:  # drained meanwhile
                pass
        self._items.append(item)
        if self._waiting:
            self._waiting = False
            if self._on_ready is not None:
                if in_loop:
                    self._on_ready(self)
                else:
                    self._loop.call_soon_threadsafe(self._on_ready, self)
            elif in_loop:
                self._event.set()
            else:
                self._loop.call_soon_threadsafe(self._event.set)

    def take(self) -> list:
        """Everything queued (``on_ready`` consumers, on the loop); the next offer tells again."""
        self._waiting = True
        return self._pop_all()

    async def drain(self) -> list:
        """Everything queued, waiting until there is something."""
        while not self._items:
            self._event.clear()
            self._waiting = True
            if self._items:  # raced with offer()
                self._waiting = False
                break
            await self._event.wait()
        return self._pop_all()

    def _pop_all(self) -> list:
        items = []
        popleft = self._items.popleft
        for _ in range(len(self._items)):  # what another thread offers meanwhile stays
            items.append(popleft())
        return items


class MavlinkIngest:
    """Links → frame checks → MAVSDK → per-system MavlinkDirect taps → ``Inbox``."""

    def __init__(self, cfg: ServiceConfig, on_system: Callable[[int, bool], Inbox | None]):
        self.cfg = cfg
        self.links = [Link.parse(u) for u in cfg.mavlink]
        self._on_system = on_system
        self._allowed = frozenset(cfg.allow_system_ids)
        self._tracked: set[int] = set()
        self._owner: dict[int, tuple[str, float]] = {}
        self._taps: dict[int, _Tap] = {}
        self._held: dict[int, collections.deque] = {}  # new systems' frames, until tapped
        # Tapped systems: their frames go straight to MAVSDK (None: a system not served).
        self._stamps: dict[int, _Stamps | None] = {}
        self._local_taps: set[int] = set()
        self._sockets: list[socket.socket] = []
        self._threads: list[threading.Thread] = []
        self._threads_stop = threading.Event()
        self._dense_links: set[int] = set()  # ports of the UDP links with dense traffic
        self._feed_lock = threading.Lock()
        self.mavsdk = None
        self.stats = collections.Counter()
        self.unknown_ids: dict[int, int] = {}
        self.conflicts: dict[int, set[str]] = {}

    # ---- lifecycle -------------------------------------------------------------------
    async def start(self) -> None:
        from mavsdk import ComponentType, Configuration, Mavsdk, log_subscribe

        self._loop = asyncio.get_running_loop()
        log_subscribe(_mavsdk_log)
        if self.cfg.active:
            config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        else:
            # No heartbeats of our own: even if a byte escaped, it would not pose as a GCS.
            config = Configuration.create_manual(245, 190, False)
        self.mavsdk = Mavsdk(config)
        self.mavsdk.subscribe_on_new_system(
            lambda _ud: self._loop.call_soon_threadsafe(self._scan_systems))
        if self.cfg.active:
            for url in self.cfg.mavlink:
                try:
                    self.mavsdk.add_any_connection_with_handle(url)
                except Exception as e:
                    raise ServiceError(f"MAVSDK cannot open {url}: {e}") from e
            return
        self.mavsdk.add_any_connection_with_handle("raw://")
        self.mavsdk.subscribe_raw_bytes_to_be_sent(self._on_outgoing)
        for link in self.links:
            await self._open(link)

    async def _open(self, link: Link) -> None:
        if link.scheme == "udp":
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 2**20)
            try:
                sock.bind((link.host, link.port))
            except OSError as e:
                sock.close()
                raise ServiceError(f"cannot listen for MAVLink on udp {link.host}:{link.port}: {e}") from e
            sock.settimeout(READ_TIMEOUT_S)
            self._sockets.append(sock)
            target, name = self._udp_reader, f"udp {link.host}:{link.port}"
            log.info("listening for MAVLink on udp %s:%d (receive only)", link.host, link.port)
        elif link.scheme == "tcp":
            target, name = self._tcp_reader, f"tcp {link.host}:{link.port}"
        else:
            target, name = self._serial_reader, f"serial {link.device}"
        thread = threading.Thread(target=target, args=(link,), daemon=True, name=name)
        thread.start()
        self._threads.append(thread)

    # Each link has its own reader thread, so that MAVSDK keeps being fed even while the
    # event loop is busy; what the pipeline cannot take in time is dropped, counted, at the
    # bounded inboxes.
    def _udp_reader(self, link: Link) -> None:
        sock = self._sockets[-1]
        # Linux counts datagrams dropped for a full receive buffer (SO_RXQ_OVFL): the only
        # loss that happens before our own counters see anything.
        try:
            sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
            ancillary = socket.CMSG_SPACE(4)
        except OSError:
            ancillary = 0
        fed_at = -math.inf
        counted, window_end = 0, time.monotonic() + RATE_WINDOW_S
        while not self._threads_stop.is_set():
            batch: list[tuple[bytes, str, float]] = []
            try:
                self._receive(sock, ancillary, link, batch)
                # Traffic is dense and the last hand-over was under HOLD_S ago: gather what
                # else arrives until HOLD_S after it, and hand it all over together.
                hold_until = fed_at + HOLD_S if link.port in self._dense_links else -math.inf
                while (left := hold_until - time.monotonic()) > 0 and select.select([sock], [], [], left)[0]:
                    self._receive(sock, ancillary, link, batch)
            except socket.timeout:
                pass
            except OSError as e:
                if not self._threads_stop.is_set():
                    log.error("udp %s:%d: %s", link.host, link.port, e)
                return
            finally:
                if batch:
                    self.feed_datagrams(batch)
                    fed_at = time.monotonic()
                counted += len(batch)
                if (now := time.monotonic()) >= window_end:
                    if counted / (now - window_end + RATE_WINDOW_S) > DENSE_DATAGRAMS_S:
                        self._dense_links.add(link.port)
                    else:
                        self._dense_links.discard(link.port)
                    counted, window_end = 0, now + RATE_WINDOW_S

    @property
    def dense(self) -> bool:
        """Whether a UDP link has dense traffic (and its datagrams wait for ``HOLD_S``)."""
        return bool(self._dense_links)

    def _receive(self, sock: socket.socket, ancillary: int, link: Link, batch: list) -> None:
        data, cmsgs, _flags, addr = sock.recvmsg(65536, ancillary)
        for level, kind, value in cmsgs:
            if level == socket.SOL_SOCKET and kind == SO_RXQ_OVFL and len(value) >= 4:
                self.stats[f"udp_buffer_drops:{link.port}"] = int.from_bytes(value[:4], "little")
        batch.append((data, f"udp:{addr[0]}:{addr[1]}", time.time()))

    def _tcp_reader(self, link: Link) -> None:
        name, backoff = f"tcp:{link.host}:{link.port}", 0.5
        while not self._threads_stop.is_set():
            try:
                sock = socket.create_connection((link.host, link.port), timeout=2.0)
            except OSError as e:
                log.debug("%s: %s; retrying in %.1f s", name, e, backoff)
                self._threads_stop.wait(backoff)
                backoff = min(backoff * 2, 10.0)
                continue
            log.info("reading MAVLink from %s (receive only)", name)
            backoff, tail = 0.5, b""
            sock.settimeout(READ_TIMEOUT_S)
            with sock:
                while not self._threads_stop.is_set():
                    try:
                        data = sock.recv(65536)
                    except socket.timeout:
                        continue
                    except OSError as e:
                        log.warning("%s: %s", name, e)
                        break
                    if not data:
                        break
                    tail = self.feed(tail + data, name, stream=True)

    def _serial_reader(self, link: Link) -> None:
        import termios

        try:
            fd = os.open(link.device, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
            attrs = termios.tcgetattr(fd)
            speed = getattr(termios, f"B{link.baud}")
            attrs[4] = attrs[5] = speed
            attrs[3] = 0  # raw: no echo, no canonical mode
            termios.tcsetattr(fd, termios.TCSANOW, attrs)
        except (OSError, AttributeError, termios.error) as e:
            log.error("cannot open serial %s at %d baud: %s", link.device, link.baud, e)
            return
        tail, name = b"", f"serial:{link.device}"
        try:
            while not self._threads_stop.is_set():
                ready, _, _ = select.select([fd], [], [], READ_TIMEOUT_S)
                if not ready:
                    continue
                data = os.read(fd, 4096)
                if data:
                    tail = self.feed(tail + data, name, stream=True)
        except OSError as e:
            log.error("%s: %s", name, e)
        finally:
            os.close(fd)

    async def stop(self) -> None:
        self._threads_stop.set()
        for thread in self._threads:
            await asyncio.to_thread(thread.join, 2 * READ_TIMEOUT_S + 1.0)
        for sock in self._sockets:
            sock.close()
        if self.mavsdk is not None:
            from mavsdk import log_unsubscribe

            for tap in self._taps.values():
                tap.plugin.destroy()
            self._taps.clear()
            self.mavsdk.destroy()
            log_unsubscribe()
            self.mavsdk = None

    # ---- bytes in --------------------------------------------------------------------
    def feed(self, data: bytes, source: str, stream: bool = False) -> bytes:
        """Check frames of ``data`` from ``source`` and pass the accepted ones to MAVSDK.

        Any thread (one lock for all links). Returns the incomplete tail (for stream
        links, to prepend to the next read)."""
        with self._feed_lock:
            return self._feed(data, source, stream)

    def feed_datagrams(self, datagrams: list[tuple[bytes, str, float]]) -> None:
        """``feed`` of several ``(datagram, source, received t_s)`` in a row, still one MAVSDK
        call each: joined into one buffer, MAVSDK's ``raw://`` connection lost some of their
        messages."""
        with self._feed_lock:
            for data, source, received_s in datagrams:
                self._feed(data, source, False, received_s)

    def _feed(self, data: bytes, source: str, stream: bool, received_s: float | None = None) -> bytes:
        frames, tail, garbage = split_frames(data)
        stats = self.stats
        stats["bytes_received"] += len(data)
        if garbage:
            stats["garbage_bytes"] += garbage
        if not stream and tail:
            stats["truncated_frames"] += 1
            tail = b""
        accepted = []
        ok = 0
        now = time.monotonic()
        received_s = time.time() if received_s is None else received_s
        for frame in frames:
            sid = frame.system_id
            if sid not in self._tracked and not self._admit(frame):
                continue
            owner = self._owner.get(sid)
            if owner is not None and owner[0] != source and now - owner[1] < SOURCE_HANDOVER_S:
                stats["conflict_frames"] += 1
                claimants = self.conflicts.setdefault(sid, {owner[0]})
                if source not in claimants:
                    claimants.add(source)
                    log.warning("system id %d claimed by two sources: %s", sid, ", ".join(sorted(claimants)))
                continue
            self._owner[sid] = (source, now)
            ok += 1
            if frame.message_id not in FED_MESSAGE_IDS:
                stats["frames_unused"] += 1
                continue
            stamps = self._stamps.get(sid, _UNTAPPED)
            if stamps is _UNTAPPED:
                self._hold(frame, received_s, accepted)
                continue
            accepted.append(frame.data)
            if stamps is not None:
                stamps.add(frame, received_s)
        stats["frames"] += ok
        if accepted and self.mavsdk is not None:
            self.mavsdk.pass_received_raw_bytes(b"".join(accepted))
        return tail

    def _hold(self, frame, received_s: float, accepted: list) -> None:
        """Keep a frame of a system that has no tap yet (feed lock held). Its first frame,
        which makes MAVSDK create the system, and its heartbeats, which make MAVSDK report
        it (and so make its tap), go to MAVSDK at once too."""
        held = self._held.get(frame.system_id)
        if held is None:
            held = self._held[frame.system_id] = collections.deque()
            accepted.append(frame.data)
        elif frame.message_id == 0:  # HEARTBEAT
            accepted.append(frame.data)
        if len(held) >= HELD_FRAMES:
            held.popleft()
            self.stats["held_frames_dropped"] += 1
        held.append((frame, received_s))

    def _release(self, sid: int, stamps: "_Stamps | None") -> None:
        """``sid`` has its tap (``stamps``; None: not served): what it sent so far goes to
        MAVSDK (again, for the frames that went at once), and from now on its frames go
        straight there (feed lock held)."""
        self._stamps[sid] = stamps
        for frame, received_s in self._held.pop(sid, ()):
            if stamps is not None:
                stamps.add(frame, received_s)
            self.mavsdk.pass_received_raw_bytes(frame.data)  # one call each, as in feed_datagrams

    def _admit(self, frame) -> bool:
        """Whether a frame of a not yet tracked system id starts tracking it."""
        sid = frame.system_id
        if self._allowed and sid not in self._allowed:
            return self._unknown(sid)
        if not crc_ok(frame):
            self.stats["bad_crc_new_id"] += 1
            return False
        if len(self._tracked) >= self.cfg.max_vehicles:
            return self._unknown(sid)
        self._tracked.add(sid)
        return True

    def _unknown(self, sid: int) -> bool:
        self.stats["unknown_id_frames"] += 1
        if sid in self.unknown_ids or len(self.unknown_ids) < MAX_UNKNOWN_IDS_REPORTED:
            if sid not in self.unknown_ids:
                log.warning("ignoring MAVLink system id %d (not allowed or over max_vehicles)", sid)
            self.unknown_ids[sid] = self.unknown_ids.get(sid, 0) + 1
        return False

    def _on_outgoing(self, data: bytes) -> None:
        # MAVSDK's heartbeats, pings and requests: a passive monitor drops them all.
        self.stats["outgoing_dropped_bytes"] += len(data)

    # ---- systems ---------------------------------------------------------------------
    def _scan_systems(self) -> None:
        from mavsdk.plugins.mavlink_direct import MavlinkDirect

        if self.mavsdk is None:
            return
        for system in self.mavsdk.get_systems():
            sid = system.get_system_id()
            if sid in self._taps:
                continue
            inbox = self._on_system(sid, system.has_autopilot())
            # Under the feed lock: no frame of it reaches MAVSDK between the subscription and
            # the release of what it sent before, which the tap would then see twice.
            with self._feed_lock:
                if inbox is None:
                    self._taps[sid] = _Tap(system, _NoTap(), None)
                    self._release(sid, None)
                    continue
                tap, stamps = MavlinkDirect(system), _Stamps(MESSAGES)
                on_message = _callback(inbox.offer, stamps.queue)
                for name in MESSAGES:
                    tap.subscribe_message(name, on_message)
                self._taps[sid] = _Tap(system, tap, on_message)
                self._release(sid, stamps)

    def subscribe_local(self, system_id: int) -> bool:
        """Also deliver ``LOCAL_MESSAGES`` of ``system_id`` (a vehicle without a global
        position); whether that subscribed now. Event loop thread, like ``_scan_systems``."""
        tap = self._taps.get(system_id)
        if tap is None or tap.callback is None or system_id in self._local_taps:
            return False
        with self._feed_lock:  # their stamps from the first frame the tap will see
            self._stamps[system_id].subscribe(LOCAL_MESSAGES)
            for name in LOCAL_MESSAGES:
                tap.plugin.subscribe_message(name, tap.callback)
        self._local_taps.add(system_id)
        return True

    pid = None  # runs in this process

    def dropped(self, system_id: int) -> int:
        """Items of ``system_id`` dropped before its inbox: none, callbacks offer directly."""
        return 0

    def report(self) -> dict:
        out = dict(self.stats)
        out["mavsdk_callbacks_dropped"] = mavsdk_callbacks_dropped
        out["tracked_system_ids"] = len(self._tracked)
        out["local_position_taps"] = sorted(self._local_taps)
        out["unknown_system_ids"] = dict(sorted(self.unknown_ids.items()))
        out["conflicting_system_ids"] = {k: sorted(v) for k, v in self.conflicts.items()}
        return out


class _Stamps:
    """When each of a tapped system's frames was read, for the messages its tap subscribes
    to: ``(name, received t_s)`` in the order they went to MAVSDK, which delivers them in
    that order. The feed adds (feed lock held), the tap's callback takes."""

    __slots__ = ("names", "queue")

    def __init__(self, names):
        self.names: dict[int, str] = {}
        self.queue: collections.deque = collections.deque(maxlen=STAMPS_KEPT)
        self.subscribe(names)

    def subscribe(self, names) -> None:
        self.names.update({_MESSAGE_IDS[n]: n for n in names})

    def add(self, frame, received_s: float) -> None:
        name = self.names.get(frame.message_id)
        if name is not None:
            self.queue.append((name, received_s))


_UNTAPPED = object()


def _callback(offer: Callable, received: collections.deque) -> Callable:
    """A MavlinkDirect subscriber that offers each message to an inbox, stamped with the time
    its bytes were read: the ``(name, time)`` at the head of ``received``, skipping any whose
    frame MAVSDK did not deliver (a bad checksum); now, if there is none."""
    clock = time.time

    def on_message(msg, _ud):
        if not getattr(_callback_thread, "pinned", False):
            pin_thread_state()
        name, t_s = msg.message_name, None
        while received and t_s is None:
            held_name, held_t_s = received.popleft()
            if held_name == name:
                t_s = held_t_s
        offer((t_s or clock(), msg.component_id, name, msg.fields_json))

    return on_message


#: Per thread state: ``pinned`` is set once ``pin_thread_state`` kept it (and lost with it).
_callback_thread = threading.local()


def pin_thread_state() -> None:
    """Keep this foreign (MAVSDK) thread's Python thread state for its whole life.

    ctypes runs a callback from a thread Python did not start under
    ``PyGILState_Ensure``/``Release``; with no other reference, ``Release`` deletes the
    thread state it made, so every callback allocated and freed one (its frame stack is
    an ``mmap``, whose ``munmap`` interrupts every core to flush TLBs). One extra
    ``Ensure``, never released, keeps it: later callbacks only take and drop the GIL."""
    import ctypes

    ctypes.pythonapi.PyGILState_Ensure.restype = ctypes.c_int
    ctypes.pythonapi.PyGILState_Ensure()
    _callback_thread.pinned = True


class _NoTap:
    def destroy(self) -> None:
        pass


class _Tap(NamedTuple):
    system: object  # mavsdk System (kept alive with its plugin)
    plugin: object  # its MavlinkDirect, or _NoTap for a system that is not served
    callback: Callable | None


#: MAVSDK's own count of subscription callbacks it dropped (from its log line).
mavsdk_callbacks_dropped = 0
_DROPPED = re.compile(r"Dropping subscription callbacks \((\d+) so far\)")


def _mavsdk_log(level, message: str, file, line) -> bool:
    global mavsdk_callbacks_dropped
    m = _DROPPED.search(message)
    if m:
        mavsdk_callbacks_dropped = max(mavsdk_callbacks_dropped, int(m.group(1)))
    log.log({0: logging.DEBUG, 1: logging.DEBUG, 2: logging.INFO}.get(int(level), logging.WARNING),
            "mavsdk: %s", message)
    return True  # keep MAVSDK from printing to stderr itself
