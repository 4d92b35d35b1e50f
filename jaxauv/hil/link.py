"""The host's end of the serial link: open a port safely, send messages, collect what arrives.

``open_port`` takes a device path (``/dev/ttyACM0``, a pty), a pyserial URL
(``socket://host:port``, ``loop://``, ``spy://...``) or ``auto`` (the first
port with the Due's native USB id 2341:003e).  It refuses 1200 baud: on a
Due, opening either USB port at 1200 baud and closing it erases the flash.
"""

from __future__ import annotations

import select
import time

from ..io import ConfigError
from . import protocol as P

DUE_NATIVE_USB = (0x2341, 0x003E)
"""Arduino Due native port (SerialUSB): ignores the baud setting and does not reset on open."""
DUE_PROGRAMMING_USB = (0x2341, 0x003D)
"""Arduino Due programming port: resets the board on open."""
FORBIDDEN_BAUD = 1200
DEFAULT_BAUD = 115200


def find_due() -> str:
    """Device path of the first Due native USB port; ConfigError naming what was found otherwise."""
    from serial.tools import list_ports

    ports = list(list_ports.comports())
    for p in ports:
        if (p.vid, p.pid) == DUE_NATIVE_USB:
            return p.device
    prog = [p.device for p in ports if (p.vid, p.pid) == DUE_PROGRAMMING_USB]
    hint = (f"; {', '.join(prog)} is the Due's programming port (2341:003d): use the native USB port"
            if prog else "")
    raise ConfigError(f"--port auto: no Arduino Due native USB port (2341:003e) found among "
                      f"{len(ports)} serial ports{hint}")


def check_baud(baud) -> int:
    if isinstance(baud, bool) or not isinstance(baud, int) or baud <= 0:
        raise ConfigError(f"--baud: expected a positive integer, got {baud!r}")
    if baud == FORBIDDEN_BAUD:
        raise ConfigError("--baud: 1200 baud is refused: opening a Due at 1200 baud and closing it erases "
                          "its flash (the bootloader trigger)")
    return baud


def open_port(url: str, baud: int = DEFAULT_BAUD):
    """A non-blocking pyserial port for a path, a pyserial URL or ``auto``."""
    import serial

    check_baud(baud)
    if url == "auto":
        url = find_due()
    try:
        port = serial.serial_for_url(url, baudrate=baud, timeout=0, write_timeout=1.0)
    except (serial.SerialException, ValueError, OSError) as exc:
        raise ConfigError(f"--port {url}: cannot open: {str(exc).splitlines()[0]}") from None
    return port


class LinkLost(RuntimeError):
    """The port went away under the loop (device closed, cable pulled)."""


class Link:
    """Messages over an open port: ``send(message)`` and ``poll(timeout) -> list``.

    Each message type has its own sequence counter (``next_seq``).  Counts
    frames sent; the decoder counts frames accepted and rejected.
    """

    def __init__(self, port):
        self.port = port
        self.decoder = P.Decoder()
        self._seq = {}
        self.sent = 0
        self.closed = False

    def next_seq(self, name: str) -> int:
        s = (self._seq.get(name, 0) + 1) & 0xFFFF
        self._seq[name] = s
        return s

    def send(self, message) -> None:
        try:
            self.port.write(P.encode(message))
        except OSError as exc:
            raise LinkLost(f"link lost: {str(exc).splitlines()[0]}") from None
        self.sent += 1

    def _read(self) -> bytes:
        try:
            n = self.port.in_waiting
            return self.port.read(n) if n else b""
        except OSError as exc:  # pyserial's SerialException is an OSError; a pty whose master closed gives EIO
            raise LinkLost(f"link lost: {str(exc).splitlines()[0]}") from None

    def _wait(self, timeout: float) -> None:
        try:
            fd = self.port.fileno()
        except Exception:  # URL ports without a descriptor (loop://)
            fd = None
        if fd is None:
            time.sleep(min(timeout, 0.001))
        else:
            select.select([fd], [], [], timeout)

    def poll(self, timeout: float = 0.0) -> list:
        """Messages that arrived, waiting up to ``timeout`` seconds for the first one.

        Raises :class:`LinkLost` when the port went away (the device closed
        its end, the cable was pulled)."""
        out = self.decoder.feed(self._read())
        deadline = time.monotonic() + timeout
        while not out:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            self._wait(left)
            out += self.decoder.feed(self._read())
        return out

    def wait_for(self, predicate, timeout: float, sink=None):
        """The first message for which ``predicate`` holds, or None after ``timeout`` s; every other
        message goes to ``sink``."""
        deadline = time.monotonic() + timeout
        found = None
        while found is None:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            for m in self.poll(min(left, 0.05)):
                if found is None and predicate(m):
                    found = m
                elif sink is not None:
                    sink(m)
        return found

    def close(self):
        if not self.closed:
            self.closed = True
            self.port.close()
