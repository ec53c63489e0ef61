"""The MAVSDK ingest in a child process of its own (``service.ingest_process``, the default).

``IngestProcess`` has ``MavlinkIngest``'s interface (``start``, ``stop``, ``subscribe_local``,
``dropped``, ``report``, ``pid``) and runs it, with its ``Mavsdk`` instance and its reader and callback threads,
in a child process. The child forwards what its taps receive, in order and in batches,
over its stdout pipe (``monitor.pipe`` frames); the parent's event loop reads that pipe
itself (``add_reader``) and offers each item to the vehicle's ``Inbox``.

Why: in one process, MAVSDK's callback thread (about 50 callbacks a second per vehicle)
and the UDP reader take the interpreter lock hundreds to thousands of times a second
from the event loop; each hand-over costs the loop more than the callback itself. Measured
with ``uavmon bench service`` (README, "Speed and scale").

The child ignores SIGINT and SIGTERM (the parent stops it, after its vehicles' tasks) and
ends when its stdin closes (the parent is gone). A child that ends on its own is started
again after ``RESTART_S``; its systems are rediscovered and continue their flights.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import os
import pickle
import threading
import time
from typing import Callable

from .config import ServiceConfig
from .errors import MonitorError, ServiceError
from .ingest import Inbox, Link, MavlinkIngest
from .pipe import HEADER, child_streams, close, read_frame, spawn, write_frame

log = logging.getLogger("uavmon.ingest")

RESTART_S = 1.0
#: The child sends its counters this often (``report`` between two of them is that old).
REPORT_INTERVAL_S = 1.0
STOP_TIMEOUT_S = 5.0
#: While a link has dense traffic (``MavlinkIngest.dense``) the child writes at most this
#: often: what its taps receive within that time of the last write waits for the next, so
#: that thousands of messages a second cost it and the parent one write and one wake-up each
#: few milliseconds rather than one per message; otherwise it writes at once.
FORWARD_INTERVAL_S = 0.008


class IngestProcess:
    """``MavlinkIngest`` in a child process; the parent side."""

    def __init__(self, cfg: ServiceConfig, on_system: Callable[[int, bool], Inbox | None]):
        self.cfg = cfg
        self.links = [Link.parse(u) for u in cfg.mavlink]  # a bad link fails here, as in-process
        self._on_system = on_system
        self._inboxes: dict[int, Inbox | None] = {}
        self._local: set[int] = set()
        self._report: dict = {}
        self._proc = None
        self._buf = bytearray()
        self._ended: asyncio.Future | None = None
        self._stopping = False
        self.restarts = 0

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        await self._spawn()

    async def _spawn(self) -> None:
        proc = spawn("monitor.ingest_process._child_main")
        try:
            write_frame(proc.stdin.fileno(), (self.cfg, logging.getLogger("uavmon").getEffectiveLevel()))
            first = await asyncio.to_thread(read_frame, proc.stdout.fileno())
        except (OSError, EOFError, pickle.UnpicklingError):
            first = None
        if first is None or first[0] != "started":
            close(proc, 2.0)
            raise ServiceError(first[1] if first else "the MAVLink ingest process ended while starting")
        self._proc, self._buf = proc, bytearray()
        self._ended = self._loop.create_future()
        fd = proc.stdout.fileno()
        os.set_blocking(fd, False)
        self._loop.add_reader(fd, self._readable, fd)
        for sid in self._local:
            write_frame(proc.stdin.fileno(), ("subscribe_local", sid))

    # ---- the child's stream, on the event loop ------------------------------------------
    def _readable(self, fd: int) -> None:
        try:
            chunk = os.read(fd, 1 << 20)
        except BlockingIOError:
            return
        except OSError:
            chunk = b""
        if not chunk:
            self._loop.remove_reader(fd)
            self._ended.set_result(None)
            if not self._stopping:
                self._loop.create_task(self._restart())
            return
        buf = self._buf
        buf += chunk
        pos, size = 0, len(buf)
        while size - pos >= HEADER.size:
            (n,) = HEADER.unpack_from(buf, pos)
            end = pos + HEADER.size + n
            if end > size:
                break
            try:
                self._dispatch(pickle.loads(buf[pos + HEADER.size:end]))
            except Exception:  # noqa: BLE001 - one bad frame must not replay the others
                log.exception("MAVLink ingest process: a frame could not be handled")
            pos = end
        del buf[:pos]

    def _dispatch(self, msg: tuple) -> None:
        if msg[0] == "items":
            inboxes = self._inboxes
            for sid, item in msg[1]:
                if item.__class__ is bool:  # a new system, and whether it is an autopilot
                    if sid not in inboxes:
                        inboxes[sid] = self._on_system(sid, item)
                    continue
                inbox = inboxes.get(sid)
                if inbox is not None:
                    inbox.offer(item, in_loop=True)
        elif msg[0] == "report":
            self._report = msg[1]

    async def _restart(self) -> None:
        proc, self._proc = self._proc, None
        await asyncio.to_thread(close, proc, 1.0)
        log.error("the MAVLink ingest process ended (exit code %s); starting it again in %.0f s",
                  proc.returncode, RESTART_S)
        while not self._stopping:
            await asyncio.sleep(RESTART_S)
            if self._stopping:
                return
            try:
                await self._spawn()
                self.restarts += 1
                return
            except MonitorError as e:
                log.error("the MAVLink ingest process cannot start again: %s", e)

    # ---- the interface of MavlinkIngest --------------------------------------------------
    def subscribe_local(self, system_id: int) -> bool:
        if system_id in self._local or self._inboxes.get(system_id) is None:
            return False
        self._local.add(system_id)
        if self._proc is not None:
            try:
                write_frame(self._proc.stdin.fileno(), ("subscribe_local", system_id))
            except OSError:
                pass  # it is being restarted, and will be told again
        return True

    async def stop(self) -> None:
        self._stopping = True
        proc = self._proc
        if proc is None:
            return
        try:
            write_frame(proc.stdin.fileno(), ("stop",))
            await asyncio.wait_for(asyncio.shield(self._ended), STOP_TIMEOUT_S)
        except (OSError, asyncio.TimeoutError):
            log.warning("the MAVLink ingest process did not stop within %.0f s", STOP_TIMEOUT_S)
            self._loop.remove_reader(proc.stdout.fileno())
        await asyncio.to_thread(close, proc, 2.0)
        self._proc = None

    @property
    def pid(self) -> int | None:
        """The child's process id while it runs."""
        return self._proc.pid if self._proc is not None else None

    def dropped(self, system_id: int) -> int:
        """Items of ``system_id`` the child dropped while this process did not read."""
        return self._report.get("forward_dropped", {}).get(system_id, 0)

    def report(self) -> dict:
        out = dict(self._report)
        out["ingest_process_restarts"] = self.restarts
        return out


# ---- the child ---------------------------------------------------------------------------
class _Outbox:
    """The child's side of the stream: any thread appends, one thread writes batches.

    Bounded like the inboxes behind it: while the parent does not read (a stalled event
    loop), at most ``maxlen`` items wait; beyond, the oldest is dropped and counted for
    its vehicle (``forward_dropped``)."""

    def __init__(self, fd: int, maxlen: int):
        self.fd = fd
        self.maxlen = maxlen
        self.items: collections.deque = collections.deque()
        self.dropped: collections.Counter = collections.Counter()
        self.sent = self.written = 0  # control messages (each counter has one writing thread)
        self.wake = threading.Event()
        self.busy: Callable[[], bool] = lambda: True  # whether to gather (see FORWARD_INTERVAL_S)
        self.thread = threading.Thread(target=self._run, name="uavmon-ingest-out", daemon=True)

    def add(self, event: tuple) -> None:
        items = self.items
        if len(items) >= self.maxlen:
            self._drop_oldest()
        items.append(event)
        if not self.wake.is_set():
            self.wake.set()

    def _drop_oldest(self) -> None:
        held = []  # control messages keep their place
        try:
            while True:
                old = self.items.popleft()
                if old[0] != "ctl":
                    self.dropped[old[0]] += 1
                    break
                held.append(old)
        except IndexError:  # written meanwhile
            pass
        self.items.extendleft(reversed(held))

    def send(self, msg: tuple | None) -> None:
        """A control message (None: the end), after every item added before it."""
        self.sent += 1
        self.items.append(("ctl", msg))
        self.wake.set()

    def _run(self) -> None:
        items, popleft = self.items, self.items.popleft
        last_write = 0.0
        while True:
            self.wake.wait()
            hold = last_write + FORWARD_INTERVAL_S - time.monotonic()
            if hold > 0 and self.busy():  # gather until then, for one write and one wake-up of the parent
                time.sleep(hold)
            last_write = time.monotonic()
            self.wake.clear()
            batch = []
            for _ in range(len(items)):
                try:
                    event = popleft()
                except IndexError:  # dropped meanwhile (``_drop_oldest``)
                    break
                if event[0] == "ctl":
                    self._write(batch)
                    batch = []
                    if event[1] is None:
                        return
                    self._write_msg(event[1])
                    self.written += 1
                else:
                    batch.append(event)
            self._write(batch)

    def _write(self, batch: list) -> None:
        if batch:
            self._write_msg(("items", batch))

    def _write_msg(self, msg: tuple) -> None:
        try:
            write_frame(self.fd, msg)
        except OSError:  # the parent is gone: the child is ending too
            pass

    def close(self) -> None:
        self.send(None)
        self.thread.join(STOP_TIMEOUT_S)


class _Forward:
    """What the child's taps see as a vehicle's inbox."""

    __slots__ = ("offer",)

    def __init__(self, system_id: int, out: _Outbox):
        add = out.add
        self.offer = lambda item: add((system_id, item))


def _child_main() -> None:
    inp, out = child_streams()
    cfg, level = read_frame(inp)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    asyncio.run(_child(cfg, inp, out))


async def _child(cfg: ServiceConfig, inp: int, out_fd: int) -> None:
    loop = asyncio.get_running_loop()
    out = _Outbox(out_fd, cfg.queue_size * cfg.max_vehicles)
    ingest: MavlinkIngest

    def on_system(sid: int, has_autopilot: bool) -> _Forward:
        out.add((sid, bool(has_autopilot)))
        if sid in wanted_local:  # asked for before a restart: once its tap exists (after this)
            loop.call_soon(ingest.subscribe_local, sid)
        return _Forward(sid, out)

    wanted_local: set[int] = set()
    ingest = MavlinkIngest(cfg, on_system)
    out.busy = lambda: ingest.dense
    try:
        await ingest.start()
    except MonitorError as e:
        write_frame(out_fd, ("error", str(e)))
        await ingest.stop()
        return
    write_frame(out_fd, ("started",))
    out.thread.start()
    stop = asyncio.Event()

    def control() -> None:  # stdin: the parent's requests; its end is the parent's end
        while True:
            try:
                msg = read_frame(inp)
            except (OSError, EOFError, pickle.UnpicklingError):
                msg = None
            if msg is None or msg[0] == "stop":
                loop.call_soon_threadsafe(stop.set)
                return
            if msg[0] == "subscribe_local":
                wanted_local.add(msg[1])
                loop.call_soon_threadsafe(ingest.subscribe_local, msg[1])

    threading.Thread(target=control, name="uavmon-ingest-control", daemon=True).start()

    def report() -> dict:
        return dict(ingest.report(), forward_dropped=dict(out.dropped))

    while not stop.is_set():
        if out.sent == out.written:  # no report waits (a parent that does not read)
            out.send(("report", report()))
        try:
            await asyncio.wait_for(stop.wait(), REPORT_INTERVAL_S)
        except asyncio.TimeoutError:
            pass
    await ingest.stop()
    out.send(("report", report()))
    out.close()
