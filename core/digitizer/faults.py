"""Seeded fault injection for the digitizer link (tests, benchmarks, the simulator).

A fault specification is a comma-separated list of ``key=value``::

    seed=N          random seed (default 0); the same seed and byte stream give the same faults
    corrupt=P       per-byte probability that a byte is replaced by another value
    drop=P          per-byte probability that a byte is lost
    dir=rx|tx|both  direction the byte faults act on (default both; for the simulator
                    tx is device -> host, for the URL handler rx is device -> host)
    stall=P:S       per-transfer-burst probability P of a stall of S seconds
    dead=N:S        after N bytes (device -> host) stop answering for S seconds, then come back
    unplug=N:S      after N bytes (device -> host) the port vanishes (read/write raise, as on a
                    USB unplug) and cannot be reopened for S seconds (URL handler only)
    slow=F          a slow device: it runs at F times the line rate (0 < F <= 1)

e.g. ``corrupt=1e-4,drop=1e-3,seed=7``.  The same syntax serves
``reflectlab digitizer-sim --fault SPEC`` and the pyserial URL handler
``fault://<inner url or path>#<SPEC>`` registered by
:mod:`reflectlab.core.digitizer` (``fault://socket://127.0.0.1:5000#drop=1e-3``).

Byte faults are drawn as geometric gaps between events, so the outcome
depends on the byte stream only, not on how it is cut into reads and writes.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Optional, Tuple

import numpy as np
import serial
from serial.serialutil import PortNotOpenError, SerialBase, SerialException

from ..errors import FormatError


@dataclass(frozen=True)
class FaultSpec:
    """Parsed fault specification (see the module docstring)."""

    seed: int = 0
    corrupt: float = 0.0
    drop: float = 0.0
    direction: str = "both"
    stall: Tuple[float, float] = (0.0, 0.0)
    dead: Optional[Tuple[int, float]] = None
    unplug: Optional[Tuple[int, float]] = None
    slow: float = 1.0
    text: str = field(default="", compare=False)

    @property
    def any_byte_faults(self) -> bool:
        return self.corrupt > 0 or self.drop > 0

    def acts_on(self, direction: str) -> bool:
        return self.direction in ("both", direction)


def parse_fault_spec(text: Optional[str]) -> FaultSpec:
    """Parse a fault specification; raise :class:`FormatError` naming the bad part."""
    if not text:
        return FaultSpec()
    values: dict = {"text": text}
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        key, sep, value = part.partition("=")
        key = key.strip().lower()
        try:
            if not sep:
                raise ValueError("expected key=value")
            if key == "seed":
                values["seed"] = int(value)
            elif key in ("corrupt", "drop"):
                p = float(value)
                if not 0.0 <= p < 1.0:
                    raise ValueError("a probability in [0, 1)")
                values[key] = p
            elif key == "dir":
                if value not in ("rx", "tx", "both"):
                    raise ValueError("rx, tx or both")
                values["direction"] = value
            elif key == "stall":
                p, s = value.split(":")
                values["stall"] = (float(p), float(s))
                if not (0 <= values["stall"][0] <= 1 and values["stall"][1] >= 0):
                    raise ValueError("P:S with P in [0, 1] and S >= 0 seconds")
            elif key in ("dead", "unplug"):
                n, s = value.split(":")
                values[key] = (int(float(n)), float(s))
                if values[key][0] < 0 or values[key][1] < 0:
                    raise ValueError("N:S with N >= 0 bytes and S >= 0 seconds")
            elif key == "slow":
                f = float(value)
                if not 0.0 < f <= 1.0:
                    raise ValueError("a factor in (0, 1]")
                values["slow"] = f
            else:
                raise ValueError("unknown key; known: seed, corrupt, drop, dir, stall, dead, unplug, slow")
        except ValueError as exc:
            raise FormatError(f"fault specification {text!r}: bad part {part!r} ({exc})") from None
    return FaultSpec(**values)


class ByteFaults:
    """Corrupts and drops bytes of one direction of a stream, reproducibly."""

    def __init__(self, corrupt: float, drop: float, rng: np.random.Generator) -> None:
        self.corrupt_p = float(corrupt)
        self.drop_p = float(drop)
        # one stream of random numbers per kind of draw, so that the outcome does
        # not depend on how the byte stream is cut into calls
        streams = rng.bit_generator.seed_seq.spawn(3) if hasattr(rng.bit_generator, "seed_seq") else None
        self._rngs = {k: np.random.default_rng(s) for k, s in zip(("_to_corrupt", "_to_drop", "value"), streams)}
        self._to_corrupt = self._gap(self.corrupt_p, "_to_corrupt")
        self._to_drop = self._gap(self.drop_p, "_to_drop")
        self.corrupted = 0
        self.dropped = 0
        self.bytes_seen = 0

    def _gap(self, p: float, kind: str) -> int:
        return int(self._rngs[kind].geometric(p)) if p > 0 else -1

    def _events(self, attr: str, p: float, n: int) -> list:
        """Indices in ``range(n)`` where the next events of this kind fall."""
        left = getattr(self, attr)
        if left < 0:
            return []
        out = []
        pos = 0
        while pos + left <= n:
            pos += left
            out.append(pos - 1)
            left = self._gap(p, attr)
        setattr(self, attr, left - (n - pos))
        return out

    def apply(self, data: bytes) -> bytes:
        """``data`` with this direction's faults applied."""
        n = len(data)
        self.bytes_seen += n
        if n == 0 or (self.corrupt_p <= 0 and self.drop_p <= 0):
            return data
        hits = self._events("_to_corrupt", self.corrupt_p, n)
        drops = self._events("_to_drop", self.drop_p, n)
        if not hits and not drops:
            return data
        out = bytearray(data)
        for i in hits:
            out[i] ^= int(self._rngs["value"].integers(1, 256))
        self.corrupted += len(hits)
        if drops:
            for i in reversed(drops):
                del out[i]
            self.dropped += len(drops)
        return bytes(out)


class LinkFaults:
    """Both directions' byte faults plus stalls, for one end of a link.

    ``rx``/``tx`` name the directions as seen by the party that owns this object.
    """

    def __init__(self, spec: FaultSpec, rx_name: str = "rx", tx_name: str = "tx") -> None:
        self.spec = spec
        seeds = np.random.SeedSequence(spec.seed).spawn(3)
        self.rx = ByteFaults(spec.corrupt if spec.acts_on(rx_name) else 0.0,
                             spec.drop if spec.acts_on(rx_name) else 0.0, np.random.default_rng(seeds[0]))
        self.tx = ByteFaults(spec.corrupt if spec.acts_on(tx_name) else 0.0,
                             spec.drop if spec.acts_on(tx_name) else 0.0, np.random.default_rng(seeds[1]))
        self._stall_rng = np.random.default_rng(seeds[2])
        self.stalls = 0

    def stall_s(self) -> float:
        """Seconds to stall before the next burst (0 most of the time)."""
        p, s = self.spec.stall
        if p > 0 and s > 0 and self._stall_rng.random() < p:
            self.stalls += 1
            return s
        return 0.0


def split_fault_url(url: str) -> Tuple[str, FaultSpec]:
    """``fault://INNER#SPEC`` -> (INNER, FaultSpec)."""
    if not url.lower().startswith("fault://"):
        raise SerialException(f"not a fault:// URL: {url!r}")
    rest = url[len("fault://"):]
    inner, _, spec = rest.partition("#")
    if not inner:
        raise SerialException(f"fault URL {url!r} names no inner port (fault://<url or path>#<spec>)")
    try:
        return inner, parse_fault_spec(spec)
    except FormatError as exc:
        raise SerialException(str(exc)) from None


class FaultSerial(SerialBase):
    """pyserial port class for ``fault://INNER#SPEC``: INNER with seeded faults.

    Device -> host bytes are ``rx`` here.  ``dead`` swallows both directions
    for a while; ``unplug`` makes the port vanish (read/write raise
    :class:`SerialException`, reopening fails) for a while, then it can be
    reopened; both trigger once per port object.  ``slow`` limits the rate at
    which received bytes are handed out.
    """

    def open(self) -> None:
        if self._port is None:
            raise SerialException("port must be configured before it can be used")
        if self.is_open:
            raise SerialException("port already open")
        inner_url, spec = split_fault_url(self._port)
        state = getattr(self, "_fault_state", None)
        if state is None or state["url"] != self._port:
            state = {"url": self._port, "faults": LinkFaults(spec, "rx", "tx"), "spec": spec,
                     "rx_bytes": 0, "dead_until": None, "dead_done": False,
                     "unplugged_until": None, "unplug_done": False, "lock": threading.Lock()}
            self._fault_state = state
        until = state["unplugged_until"]
        if until is not None and time.monotonic() < until:
            raise SerialException(f"could not open port {inner_url}: no such device (unplugged)")
        state["unplugged_until"] = None
        self._inner = serial.serial_for_url(inner_url, baudrate=self._baudrate, timeout=self._timeout,
                                            write_timeout=self._write_timeout)
        self.is_open = True

    def _reconfigure_port(self) -> None:
        inner = getattr(self, "_inner", None)
        if inner is not None:
            inner.timeout = self._timeout
            inner.write_timeout = self._write_timeout

    def close(self) -> None:
        inner = getattr(self, "_inner", None)
        self._inner = None
        if inner is not None:
            inner.close()
        self.is_open = False

    def _check(self) -> None:
        if not self.is_open:
            raise PortNotOpenError()
        st = self._fault_state
        if st["unplugged_until"] is not None:
            raise SerialException("device disconnected (unplugged)")

    @property
    def in_waiting(self) -> int:
        self._check()
        return self._inner.in_waiting

    def _trigger(self, n_new: int) -> None:
        st, spec = self._fault_state, self._fault_state["spec"]
        st["rx_bytes"] += n_new
        if spec.unplug and not st["unplug_done"] and st["rx_bytes"] >= spec.unplug[0]:
            st["unplug_done"] = True
            st["unplugged_until"] = time.monotonic() + spec.unplug[1]
            inner, self._inner = self._inner, None
            inner.close()
            self.is_open = True  # still "open" from the caller's view, but every call fails
            raise SerialException("device disconnected (unplugged)")
        if spec.dead and not st["dead_done"] and st["rx_bytes"] >= spec.dead[0]:
            st["dead_done"] = True
            st["dead_until"] = time.monotonic() + spec.dead[1]

    def _dead(self) -> bool:
        st = self._fault_state
        if st["dead_until"] is None:
            return False
        if time.monotonic() < st["dead_until"]:
            return True
        st["dead_until"] = None
        return False

    def read(self, size: int = 1) -> bytes:
        self._check()
        st = self._fault_state
        faults: LinkFaults = st["faults"]
        stall = faults.stall_s()
        if stall:
            time.sleep(stall)
        data = self._inner.read(size)
        if self._dead():
            return b""
        if data:
            if st["spec"].slow < 1.0:
                time.sleep(len(data) * 10.0 / (self._baudrate * st["spec"].slow))
            self._trigger(len(data))
            data = faults.rx.apply(data)
        return data

    def write(self, data) -> int:
        self._check()
        data = bytes(data)
        if self._dead():
            return len(data)
        self._inner.write(self._fault_state["faults"].tx.apply(data))
        return len(data)

    def flush(self) -> None:
        self._check()
        self._inner.flush()

    def reset_input_buffer(self) -> None:
        self._check()
        self._inner.reset_input_buffer()

    def reset_output_buffer(self) -> None:
        self._check()
        self._inner.reset_output_buffer()

    @property
    def fault_counts(self) -> dict:
        """Faults injected so far (for tests and the benchmark)."""
        f: LinkFaults = self._fault_state["faults"]
        return {"rx_corrupted": f.rx.corrupted, "rx_dropped": f.rx.dropped, "tx_corrupted": f.tx.corrupted,
                "tx_dropped": f.tx.dropped, "stalls": f.stalls}
