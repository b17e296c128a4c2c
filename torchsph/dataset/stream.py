"""A batch's work files written while it steps.

The frames of a batch wait on its device in a ring of ``chunk`` frames (position and velocity, plus
density and pressure where the files hold them). When the ring is full its frames are copied to a
host buffer (pinned memory and an asynchronous copy on CUDA: the stepping loop does not wait for
it) and handed to the writer thread, which has a thread pool turn each member's part into the
frames of its file (the file's frame of reference, the written particles, float32, retired
particles at their crossing points) and compress them (shuffle + zlib: the bytes of HDF5's gzip
filter), then writes the chunks into each member's temporary work file (``layout.TrajectoryWriter``;
every HDF5 call of the stream is made in that one thread). Each member's data are synced to disk
chunk by chunk, so that the fsync at its close has little left to do.

``finish`` hands over the last frames; the writer then computes each member's normalisation
moments from its stored positions (kept on the host: ``stats.moments`` of the whole trajectory,
the same values as from the file), closes the files, fsyncs them and renames them to their final
names (in parallel). At most ``buffers`` chunks wait on the host: a stepping loop that runs ahead
of the writer waits for a free buffer. An error of the writer is raised in the stepping thread at
its next hand-over or at ``finish``; ``abort(j)`` drops member j's file after the writes queued
before it; ``cancel`` drops every unfinished file. A killed process leaves only temporary files.
"""
from __future__ import annotations

import dataclasses
import os
import queue
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch

from . import layout
from .stats import default_workers, moments

CHUNK_FRAMES = 8  # frames per hand-over to the writer
HOST_BUFFERS = 3  # chunks that may wait on the host


@dataclass
class MemberFile:
    """One member of a batch: its work file and where its particles sit in the system."""

    writer: layout.TrajectoryWriter
    rows: slice  # its particles in the system
    offset: np.ndarray  # (dim,) m, its offset in the system (subtracted)
    shift: np.ndarray  # (dim,) m, the file's frame (added)
    keep: np.ndarray  # (n,) bool, the particles written
    ptype: np.ndarray  # (n_written,) the written particles' types


class WorkFileStream:
    """The work files of one batch, written frame chunk by frame chunk (the module docstring)."""

    def __init__(self, members: list[MemberFile], n: int, dim: int, num_frames: int, device, dtype, exits=None,
                 bounds=None, periodic=None, chunk: int = CHUNK_FRAMES, buffers: int = HOST_BUFFERS,
                 workers: int | None = None):
        self.members = members
        self.dim = dim
        self.num_frames = num_frames
        self.exits = exits
        self.bounds, self.periodic = bounds, periodic
        names = set(members[0].writer.names) if members else set()
        self.extra = [f for f in ("density", "pressure") if f in names]
        cols = 2 * dim + len(self.extra)
        device = torch.device(device)
        self.cuda = device.type == "cuda"
        self.chunk = max(1, min(int(chunk), num_frames))
        self.ring = torch.empty((self.chunk, n, cols), dtype=dtype, device=device)
        self.free: queue.Queue = queue.Queue()
        for _ in range(max(1, buffers)):
            self.free.put(torch.empty((self.chunk, n, cols), dtype=dtype, pin_memory=self.cuda))
        self.times = np.zeros(num_frames)
        self.count = 0  # frames stored
        self.stamps: dict[int, float] = {}  # wall clock of the stores of frames 0 and 1
        self.sent = 0  # frames handed to the writer
        self.live = [True] * len(members)
        self.dropped = [False] * len(members)  # in the writer: files aborted
        self.positions = [np.empty((num_frames, int(m.keep.sum()), dim), np.float32) for m in members]
        self.speeds = [np.zeros(num_frames) for _ in members]
        # each member's written particles (indices in its rows) and, among them, its fluid ones
        self.written = [(np.flatnonzero(m.keep), np.asarray(m.ptype) == 0) for m in members]
        self.fds = [os.open(m.writer.tmp, os.O_RDONLY) for m in members]
        self._exit_count, self._exit_snapshot = -1, None
        self.tasks: queue.Queue = queue.Queue()
        self.error: BaseException | None = None
        self.cancelled = False
        self.committed: list[int] = []
        # seconds: the stepping thread's (copy), the writer's and its pool's (thread-s), after stepping (wall)
        self.spent = {"copy": 0.0, "prepare": 0.0, "compress": 0.0, "write": 0.0, "sync": 0.0}
        self.tail = {}
        # a core is left to the stepping thread
        self.pool = ThreadPoolExecutor(workers or max(1, default_workers() - 1), thread_name_prefix="work-file")
        self.thread = threading.Thread(target=self._run, name="work-file writer", daemon=True)
        self.thread.start()

    # -- the stepping thread ---------------------------------------------------------------------
    def store(self, k: int, t: float, s) -> None:
        """Frame ``k`` (time t, s) of state ``s`` (the system, on its device); frames come in order."""
        if k != self.count:
            raise ValueError(f"frame {k} stored after frame {self.count - 1}")
        parts = [s.pos, s.vel] + [(s.rho if f == "density" else s.p)[:, None] for f in self.extra]
        self.ring[k - self.sent] = torch.cat(parts, 1)
        self.times[k] = t
        if k < 2:
            self.stamps[k] = time.perf_counter()
        self.count = k + 1
        if self.count - self.sent == self.chunk:
            self._hand_over()

    @property
    def first_frame_s(self) -> float | None:
        """Seconds from frame 0 to frame 1: the steps of the first frame interval, with the
        compilation and capture of the step that the first of them pays (host clock; the GPU
        work of frame 1 is queued, not waited for, so it may lag by a few steps)."""
        return self.stamps[1] - self.stamps[0] if 1 in self.stamps and 0 in self.stamps else None

    def abort(self, j: int) -> None:
        """Drop member j's file (it failed); its frames from now on are not written."""
        if self.live[j]:
            self.live[j] = False
            self.tasks.put(("abort", j))

    def finish(self, **attrs) -> list[int]:
        """Hand over the last frames, then moments, close, fsync and rename every live member's file
        (``attrs`` and its ``retired_frame`` added); returns the members committed. Raises the
        writer's error."""
        t0 = time.perf_counter()
        if self.count > self.sent:
            self._hand_over()
        self.tasks.put(("finish", attrs, t0))
        self.tasks.put(None)
        self._wait()
        self.tail["all"] = time.perf_counter() - t0
        self._raise()
        return self.committed

    def cancel(self) -> None:
        """Stop the writer and drop every file not committed (on an error of the stepping thread)."""
        self.cancelled = True
        self.tasks.put(None)
        self._wait()
        for j, m in enumerate(self.members):
            if j not in self.committed:
                m.writer.abort()
        self._close_fds()

    def _wait(self) -> None:
        self.thread.join()
        self.pool.shutdown(wait=True, cancel_futures=True)

    def _raise(self) -> None:
        if self.error is not None:
            err, self.error = self.error, None
            raise err

    def _hand_over(self) -> None:
        t0 = time.perf_counter()
        self._raise()
        while True:  # a free host buffer (the writer returns them)
            try:
                host = self.free.get(timeout=0.1)
                break
            except queue.Empty:
                self._raise()
                if not self.thread.is_alive():
                    raise RuntimeError("the work-file writer stopped")
        n = self.count - self.sent
        host[:n].copy_(self.ring[:n], non_blocking=self.cuda)
        ready = None
        if self.cuda:
            ready = torch.cuda.Event()
            ready.record(torch.cuda.current_stream(self.ring.device))
        self.tasks.put(("frames", self.sent, n, host, ready, list(self.live), self._exits_now()))
        self.sent = self.count
        self.spent["copy"] += time.perf_counter() - t0

    def _exits_now(self):
        """The exit record as of the frames handed over (a copy, taken when it has changed)."""
        ex = self.exits
        if ex is None:
            return None
        c = ex.count
        if c != self._exit_count:
            self._exit_count = c
            self._exit_snapshot = dataclasses.replace(ex, frame=ex.frame.copy(), pos=ex.pos.copy())
        return self._exit_snapshot

    # -- the writer thread -----------------------------------------------------------------------
    def _run(self) -> None:
        try:
            while True:
                task = self.tasks.get()
                if task is None or self.cancelled:
                    return
                if task[0] == "frames":
                    self._frames(*task[1:])
                elif task[0] == "abort":
                    j = task[1]
                    if not self.dropped[j]:
                        self.dropped[j] = True
                        self.members[j].writer.abort()
                else:
                    self._commit(*task[1:])
        except BaseException as err:  # raised in the stepping thread
            self.error = err
            self.cancelled = True

    def _frames(self, k0: int, n: int, host, ready, live, exits) -> None:
        if ready is not None:
            ready.synchronize()
        block = host[:n].numpy()
        todo = [j for j in range(len(self.members)) if live[j] and not self.dropped[j]]
        futures = [self.pool.submit(self._encode, j, k0, block, exits) for j in todo]
        try:
            encoded = [f.result() for f in futures]
        finally:
            for f in futures:
                f.cancel()
            self.free.put(host)
        t0 = time.perf_counter()
        for j, (data, sync, prep, comp) in zip(todo, encoded):
            self.members[j].writer.put(k0, data)
            self.spent["sync"] += sync
            self.spent["prepare"] += prep
            self.spent["compress"] += comp
        self.spent["write"] += time.perf_counter() - t0

    def _encode(self, j: int, k0: int, block: np.ndarray, exits):
        """Member j's frames k0 .. of ``block`` (t, N, cols), encoded for its file (a pool thread);
        its data written so far are synced to disk first."""
        t0 = time.perf_counter()
        os.fdatasync(self.fds[j])
        t1 = time.perf_counter()
        m, d = self.members[j], self.dim
        a = block[:, m.rows]
        idx, fluid = self.written[j]
        pos = np.take(a[..., :d], idx, axis=1).astype(np.float64)
        vel = np.take(a[..., d:2 * d], idx, axis=1)
        if exits is not None:
            exits.apply(pos, vel, m.rows.start + idx, first=k0)
        pos = (pos - m.offset + m.shift).astype(np.float32)
        rho = np.take(a[..., 2 * d + self.extra.index("density")], idx, axis=1) if "density" in self.extra else None
        p = np.take(a[..., 2 * d + self.extra.index("pressure")], idx, axis=1) if "pressure" in self.extra else None
        t = len(pos)
        self.positions[j][k0:k0 + t] = pos
        self.speeds[j][k0:k0 + t] = layout.max_speed(vel[:, fluid])
        t2 = time.perf_counter()
        data = m.writer.encode(pos, vel, rho, p)
        return data, t1 - t0, t2 - t1, time.perf_counter() - t2

    def _commit(self, attrs: dict, t_finish: float) -> None:
        t0 = time.perf_counter()
        self.tail["last_frames"] = t0 - t_finish
        T = self.count
        todo = [j for j in range(len(self.members)) if self.live[j] and not self.dropped[j]]

        def moments_of(j):
            m = self.members[j]
            return moments(self.positions[j][:T], m.ptype, self.bounds, self.periodic)

        mom = list(self.pool.map(moments_of, todo))
        t1 = time.perf_counter()
        for j, mo in zip(todo, mom):
            m = self.members[j]
            rf = self.exits.frame[m.rows][m.keep] if self.exits is not None else None
            m.writer.series(self.times[:T], self.speeds[j][:T])
            m.writer.commit(retired_frame=rf, moments=mo, publish=False, **attrs)
        t2 = time.perf_counter()
        self._close_fds()
        list(self.pool.map(lambda j: self.members[j].writer.publish(), todo))
        self.committed = todo
        self.tail.update(moments=t1 - t0, close=t2 - t1, fsync=time.perf_counter() - t2)

    def _close_fds(self) -> None:
        for i, fd in enumerate(self.fds):
            if fd is not None:
                os.close(fd)
                self.fds[i] = None
