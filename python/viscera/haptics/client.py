"""A small haptic client for protocol v2 (v1 datagrams unless a capsule tail is sent): send poses,
receive forces, run a fixed-rate session."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable, Sequence

import numpy as np

from viscera.haptics.protocol import FORCE_SIZE, ForceMessage, pack_pose, unpack_force


def _parse(address: str | tuple[str, int]) -> tuple[str, int]:
    if isinstance(address, tuple):
        return address[0], int(address[1])
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"address {address!r} must be 'host:port', e.g. '127.0.0.1:9000'")
    return host, int(port)


class HapticClient:
    """A UDP client of the haptic server of a :class:`viscera.realtime.RealtimeLoop`.

    Parameters
    ----------
    address : str or (host, port)
        The server, e.g. ``loop.udp_address``.

    Each :meth:`send_pose` uses the next sequence number and stamps the datagram with
    ``time.perf_counter_ns()``; the server echoes both in its force reply, so the round-trip time
    of a reply is ``perf_counter_ns() - reply.client_time_ns`` on the same machine.
    """

    def __init__(self, address: str | tuple[str, int]) -> None:
        self.address = _parse(address)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("127.0.0.1" if self.address[0] in ("127.0.0.1", "localhost") else "0.0.0.0", 0))
        self.seq = 0

    def close(self) -> None:
        """Closes the socket."""
        self._sock.close()

    def __enter__(self) -> HapticClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def send_pose(
        self,
        position: Sequence[float] | None,
        *,
        radius: float | None = None,
        orientation: Sequence[float] | None = None,
        tail: Sequence[float] | None = None,
    ) -> int:
        """Sends the probe centre ``position`` [m] (None removes the probe), with ``tail`` [m] the
        capsule ``position``-``tail`` (a v2 datagram; without it a v1 one, a sphere); returns its
        sequence number."""
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        active = position is not None
        data = pack_pose(self.seq, position if active else (0.0, 0.0, 0.0), client_time_ns=time.perf_counter_ns(),
                         active=active, orientation=orientation, radius=radius,
                         tail=tail if active else None)
        self._sock.sendto(data, self.address)
        return self.seq

    def send_raw(self, data: bytes) -> None:
        """Sends arbitrary bytes (for testing how the server handles garbage)."""
        self._sock.sendto(data, self.address)

    def recv_force(self, timeout: float | None = 0.1) -> ForceMessage | None:
        """The next force reply, or None if none arrives within ``timeout`` seconds (0: poll)."""
        self._sock.settimeout(timeout)
        try:
            data, _ = self._sock.recvfrom(2048)
        except (socket.timeout, BlockingIOError):
            return None
        if len(data) != FORCE_SIZE:
            return None
        try:
            return unpack_force(data)
        except ValueError:
            return None

    def run_fixed_rate(
        self,
        rate_hz: float,
        duration_s: float,
        trajectory: Callable[[float], Sequence[float] | None],
        *,
        drain_s: float = 0.05,
    ) -> dict:
        """Sends ``trajectory(t)`` at ``rate_hz`` for ``duration_s`` seconds (absolute-deadline
        schedule, t from 0) while collecting replies, then waits ``drain_s`` for the last ones.

        Returns a dict: ``sent``, ``received``, ``lost`` (sent minus answered), ``loss`` (fraction),
        ``duplicates``, ``late_sends`` (sends more than a period behind schedule), round-trip
        latency ``rtt_median_s``, ``rtt_p99_s``, ``rtt_p999_s``, ``rtt_max_s``, the achieved
        ``send_rate_hz``, and ``forces`` (received, (m, 3) [N]) with their ``seqs`` (m,).
        """
        if not (rate_hz > 0 and duration_s > 0):
            raise ValueError("rate_hz and duration_s must be positive")
        period = 1.0 / rate_hz
        n = int(round(duration_s * rate_hz))
        sent_at: dict[int, int] = {}
        rtts: list[int] = []
        forces: list[tuple[float, float, float]] = []
        seqs: list[int] = []
        seen: set[int] = set()
        duplicates = 0
        late = 0

        def collect(wait: float = 0.0) -> None:
            # Block up to `wait` for the first reply, so replies are timestamped on arrival
            # rather than at the next poll; then drain whatever else is queued.
            nonlocal duplicates
            timeout = wait
            while True:
                reply = self.recv_force(timeout=timeout)
                timeout = 0
                if reply is None:
                    return
                if reply.seq in seen:
                    duplicates += 1
                    continue
                if reply.seq in sent_at:
                    seen.add(reply.seq)
                    rtts.append(time.perf_counter_ns() - reply.client_time_ns)
                    forces.append(reply.force)
                    seqs.append(reply.seq)

        start = time.perf_counter()
        for k in range(n):
            deadline = start + k * period
            while True:
                now = time.perf_counter()
                if now >= deadline:
                    break
                collect(wait=max(deadline - now - 1e-4, 0.0))
            if time.perf_counter() - deadline > period:
                late += 1
            seq = self.send_pose(trajectory(k * period))
            sent_at[seq] = k
            collect()
        end = time.perf_counter()
        stop = end + drain_s
        while time.perf_counter() < stop and len(seen) < n:
            collect(wait=1e-3)
        lat = np.array(rtts, dtype=float) * 1e-9
        q = (lambda p: float(np.quantile(lat, p))) if len(lat) else (lambda p: float("nan"))
        return {
            "sent": n,
            "received": len(seen),
            "lost": n - len(seen),
            "loss": (n - len(seen)) / n,
            "duplicates": duplicates,
            "late_sends": late,
            "send_rate_hz": n / max(end - start, 1e-12),
            "rtt_median_s": q(0.5),
            "rtt_p99_s": q(0.99),
            "rtt_p999_s": q(0.999),
            "rtt_max_s": float(lat.max()) if len(lat) else float("nan"),
            "forces": np.array(forces, dtype=float).reshape(-1, 3),
            "seqs": np.array(seqs, dtype=np.int64),
        }


__all__ = ["HapticClient"]
