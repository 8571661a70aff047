"""Read S300 telegrams from a serial port (RS-422 adapter, or the simulator's pseudo-terminal) in a thread.

The reader opens the port with pyserial (500 kBd 8N1 by default), feeds every byte to a
:class:`~services.driver.s300.TelegramDecoder` and calls ``callback(telegram, host_stamp)`` for each
intact telegram. ``host_stamp`` is the host clock (``time.time()``) at which the telegram's last byte
arrived (the read's arrival less the bytes that came after it in the stream), minus its transmission time
(bytes · bits per character / baud), i.e. when the scanner started sending it.

When the port vanishes or errors (cable pulled, USB adapter re-enumerated, pty closed) the reader closes
it, decodes what is complete, drops the partial telegram and reopens it with exponential backoff, forever, counting
``reconnects``. A read that completes more than one telegram means the host fell behind and the older
telegrams are stale: they are still delivered (none is lost), counted in ``stale`` and warned about.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path

import psutil
import serial

from services.driver.s300 import S300Telegram, TelegramDecoder

log = logging.getLogger("artrack.driver.serial")

Callback = Callable[[S300Telegram, float], None]


# --------------------------------------------------------------------------- pty links of a simulator
#
# `artrack sim` points a symlink at the slave side of its pseudo-terminal and writes beside it
# ``<link>.owner``: its pid, its process start time and the slave's name. After a kill -9 the link stays, and
# the kernel may give the same /dev/pts number to another program's terminal: a link whose owner is not
# alive (or whose target is no longer its slave) is stale and is never opened.


def owner_path(link: str | os.PathLike[str]) -> Path:
    p = Path(link)
    return p.with_name(p.name + ".owner")


def write_pty_owner(link: Path, slave: str) -> None:
    """Record this process as the owner of ``link`` → ``slave`` (atomically)."""
    me = psutil.Process()
    data = json.dumps({"pid": me.pid, "started": me.create_time(), "slave": slave})
    tmp = link.with_name(f".{link.name}.owner.{me.pid}")
    tmp.write_text(data, encoding="utf-8")
    os.replace(tmp, owner_path(link))


def pty_link_owner(link: str | os.PathLike[str]) -> int | None:
    """The pid of the live process that owns the pty link ``link`` (None: no owner file, or a stale one)."""
    try:
        info = json.loads(owner_path(link).read_text(encoding="utf-8"))
        pid, started, slave = int(info["pid"]), float(info["started"]), str(info["slave"])
        if os.readlink(link) != slave:
            return None
        proc = psutil.Process(pid)
        return pid if abs(proc.create_time() - started) < 1e-3 and proc.status() != psutil.STATUS_ZOMBIE else None
    except (OSError, ValueError, KeyError, TypeError, psutil.Error):
        return None


def check_pty_link(port: str) -> None:
    """Raise OSError if ``port`` is a simulator's pty link whose simulator is gone (see above)."""
    if os.path.islink(port) and owner_path(port).exists() and pty_link_owner(port) is None:
        raise OSError(f"{port} is a stale pty link (its simulator is gone); not opening it")


def remove_pty_owner(link: Path) -> None:
    with contextlib.suppress(OSError):
        owner_path(link).unlink()


class _SerialKeepingInput(serial.Serial):
    """pyserial's port, except that opening it does not discard bytes already waiting. A real UART only
    receives while open, so nothing old is kept; on a pseudo-terminal it keeps the telegrams the writer
    (the simulator) sent while the driver was starting, so the first scans are not lost."""

    def _reset_input_buffer(self) -> None:
        if not getattr(self, "_opening", False):
            super()._reset_input_buffer()

    def open(self) -> None:
        self._opening = True
        try:
            super().open()
        finally:
            self._opening = False


class SerialReader:
    """A background thread that turns a serial port into telegrams. ``start()``, then ``stop()``."""

    def __init__(self, port: str, callback: Callback, *, baud: int = 500_000, bytesize: int = 8,
                 parity: str = "N", stopbits: float = 1, min_backoff_s: float = 0.05,
                 max_backoff_s: float = 0.5,
                 read_timeout_s: float = 0.05, decoder: TelegramDecoder | None = None,
                 on_state: Callable[[bool], None] | None = None, keep_input_on_open: bool = True) -> None:
        self.port, self.callback, self.baud = port, callback, int(baud)
        self.bytesize, self.parity, self.stopbits = bytesize, parity, stopbits
        self.min_backoff_s, self.max_backoff_s = min_backoff_s, max_backoff_s
        self.read_timeout_s = read_timeout_s
        self.decoder = decoder or TelegramDecoder()
        self.on_state = on_state
        self.keep_input_on_open = keep_input_on_open
        #: Bits on the line per byte: start + data + parity + stop bits (10 for 8N1).
        self.bits_per_byte = 1 + bytesize + (0 if parity == "N" else 1) + stopbits
        self.connected = False
        self.connects = 0  # successful opens
        self.reconnects = 0  # successful opens after a loss
        self.open_failures = 0
        self.stale = 0  # telegrams that were already superseded when read
        self.callback_errors = 0
        self.last_error = ""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._serial: serial.Serial | None = None
        self._last_stale_warning = 0.0

    # ---- lifecycle

    def start(self) -> SerialReader:
        self._thread = threading.Thread(target=self._run, name=f"serial:{self.port}", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)

    def __enter__(self) -> SerialReader:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def counters(self) -> dict[str, int | bool]:
        return {**self.decoder.counters(), "reconnects": self.reconnects, "connected": self.connected,
                "stale": self.stale, "open_failures": self.open_failures}

    # ---- the thread

    def _run(self) -> None:
        backoff = self.min_backoff_s
        while not self._stop.is_set():
            try:
                check_pty_link(self.port)
                cls = _SerialKeepingInput if self.keep_input_on_open else serial.Serial
                ser = cls(self.port, self.baud, bytesize=self.bytesize, parity=self.parity,
                          stopbits=self.stopbits, timeout=self.read_timeout_s)
            except (serial.SerialException, OSError, ValueError) as exc:
                self.open_failures += 1
                self._note_error("open", exc)
                self._stop.wait(backoff)
                backoff = min(self.max_backoff_s, backoff * 2.0)
                continue
            backoff = self.min_backoff_s
            self.connects += 1
            if self.connects > 1:
                self.reconnects += 1
            self._serial = ser
            self._set_connected(True)
            log.info("serial port open", extra={"fields": {"port": self.port, "baud": self.baud,
                                                           "reconnects": self.reconnects}})
            try:
                self._read_until_error(ser)
            finally:
                self._set_connected(False)
                # a partial telegram cannot continue on a new connection: keep what is complete
                self._deliver_telegrams(self.decoder.flush(), time.time())
                try:
                    ser.close()
                except Exception:
                    pass
                self._serial = None

    def _read_until_error(self, ser: serial.Serial) -> None:
        while not self._stop.is_set():
            try:
                data = ser.read(max(1, ser.in_waiting))
            except (serial.SerialException, OSError, TypeError) as exc:
                # TypeError: pyserial on a closed fd inside select; treat like a vanished port
                self._note_error("read", exc)
                return
            if data:
                self.process(data, time.time())

    def process(self, data: bytes, arrival: float) -> None:
        """Handle bytes read from the port at host time ``arrival`` (the thread calls this for every read;
        a test or another byte source may call it directly)."""
        self._deliver_telegrams(self.decoder.feed(data), arrival)

    def _deliver_telegrams(self, telegrams: list[S300Telegram], arrival: float) -> None:
        if not telegrams:
            return
        tau = self.bits_per_byte / self.baud  # seconds per byte on the line
        # each telegram by its own last byte: every byte fed after it (noise, the next telegrams, what the
        # decoder holds back) came after it, before ``arrival``
        fed = self.decoder.fed
        stamps = [arrival - (fed - tel.offset) * tau for tel in telegrams]
        if len(telegrams) > 1:
            self.stale += len(telegrams) - 1
            now = time.monotonic()
            if now - self._last_stale_warning > 5.0:
                self._last_stale_warning = now
                log.warning("more than one telegram queued: the host is behind, data is stale",
                            extra={"fields": {"queued": len(telegrams), "stale_total": self.stale}})
        for tel, stamp in zip(telegrams, stamps, strict=True):
            try:
                self.callback(tel, stamp)
            except Exception as exc:  # the reader thread must survive a failing consumer
                self.callback_errors += 1
                self._note_error("callback", exc)

    def _set_connected(self, value: bool) -> None:
        self.connected = value
        if self.on_state is not None:
            try:
                self.on_state(value)
            except Exception:
                pass

    def _note_error(self, where: str, exc: BaseException) -> None:
        msg = f"{where}: {exc}"
        if msg != self.last_error:  # one line per distinct error, not one per retry
            log.warning("serial port problem", extra={"fields": {"port": self.port, "error": msg}})
        self.last_error = msg
