"""The work files of a batch written while it steps (torchsph.dataset.stream): the same files as
written at once after the run, a failed member's file dropped, a writer error raised in the
stepping thread with nothing left under a final name. Synthetic frames on the CPU."""
from __future__ import annotations

from types import SimpleNamespace

import h5py
import numpy as np
import pytest
import torch

from torchsph.dataset import layout, stats
from torchsph.dataset.stream import MemberFile, WorkFileStream
from torchsph.outflow import RETIRED, ExitRecord

T, DIM = 11, 2
COUNTS = (30, 24)  # particles of the two members in the system
FLUID_OF = (20, 16)  # the first ones are fluid, the rest walls


def frames(seed=0):
    """(pos, vel, rho, p) (T, N, ...) float32 of a system of two members, drifting."""
    rng = np.random.default_rng(seed)
    n = sum(COUNTS)
    x0 = rng.uniform(0.0, 1.0, (n, DIM))
    x0[COUNTS[0]:, 0] += 3.0  # member 1 sits 3 m to the right
    u = rng.normal(0.0, 0.5, (n, DIM))
    t = 0.01 * np.arange(T)[:, None, None]
    pos = (x0 + u * t + 0.1 * rng.normal(0.0, 1e-3, (T, n, DIM)).cumsum(0)).astype(np.float32)
    vel = (u + rng.normal(0.0, 0.01, (T, n, DIM))).astype(np.float32)
    rho = (1000.0 + rng.normal(0.0, 1.0, (T, n))).astype(np.float32)
    return pos, vel, rho, (rho - 1000.0) * 2500.0


def setup(tmp_path, name, fields=(), compression=1):
    starts = np.cumsum((0,) + COUNTS)
    offsets = [np.zeros(DIM), np.array([3.0, 0.0])]
    shifts = [np.array([0.5, 0.0]), np.zeros(DIM)]
    (tmp_path / name).mkdir()
    members = []
    for j, c in enumerate(COUNTS):
        ptype = np.where(np.arange(c) < FLUID_OF[j], 0, 1)
        keep = np.arange(c) < c - 4  # the last 4 wall particles are not written
        w = layout.TrajectoryWriter(tmp_path / name / f"traj_{j}.h5", T, ptype[keep], DIM, {"slot": j},
                                    compression=compression, fields=fields)
        members.append(MemberFile(w, slice(starts[j], starts[j + 1]), offsets[j], shifts[j], keep, ptype[keep]))
    return members


def exit_record():
    """The exit record of a system in the box [-1, 10]^2 m (no parking margin)."""
    box = SimpleNamespace(dim=DIM, lo=(-1.0,) * DIM, hi=(10.0,) * DIM)
    return ExitRecord.for_system(sum(COUNTS), np.full(DIM, -1.0), np.full(DIM, 10.0), box, 0.0)


def retire_at(exits, k, retire, pos):
    """Record the particles of ``retire`` {index: frame} retired by frame k, parked 2 m below x."""
    ptype = np.zeros(sum(COUNTS), int)
    for i, kr in retire.items():
        if k >= kr:
            ptype[i] = RETIRED
    new = exits.newly_retired(ptype)
    exits.record(k, 0.01 * k, new, pos[k][new] - [2.0, 0.0])


def run_stream(members, data, exits=None, retire=None, abort=None, chunk=4):
    pos, vel, rho, p = data
    s = WorkFileStream(members, pos.shape[1], DIM, T, "cpu", torch.float32, exits=exits, chunk=chunk, buffers=2,
                       workers=2)
    try:
        for k in range(T):
            if retire:
                retire_at(exits, k, retire, pos)
            if abort is not None and k == abort[1]:
                s.abort(abort[0])
            s.store(k, 0.01 * k, SimpleNamespace(pos=torch.from_numpy(pos[k]), vel=torch.from_numpy(vel[k]),
                                                 rho=torch.from_numpy(rho[k]), p=torch.from_numpy(p[k])))
        return s.finish(steps=T - 1, wall_s=1.0)
    except BaseException:
        s.cancel()
        raise


def reference(members, data, exits=None):
    """The files written at once after the run, as the pipeline did before streaming."""
    pos, vel, rho, p = data
    for j, m in enumerate(members):
        x = pos[:, m.rows].astype(np.float64)
        v = vel[:, m.rows].copy()
        if exits is not None:
            exits.apply(x, v, m.rows)
        x = np.ascontiguousarray((x - m.offset + m.shift).astype(np.float32)[:, m.keep])
        m.writer.write_frames(0.01 * np.arange(T), x, v[:, m.keep], rho[:, m.rows][:, m.keep],
                              p[:, m.rows][:, m.keep])
        rf = exits.frame[m.rows][m.keep] if exits is not None else None
        m.writer.commit(retired_frame=rf, moments=stats.moments(x, m.ptype), steps=T - 1, wall_s=1.0)


def assert_same_files(a, b):
    with h5py.File(a) as f, h5py.File(b) as g:
        assert sorted(f) == sorted(g)
        for name in f:
            x, y = f[name], g[name]
            assert x.dtype == y.dtype and x.shape == y.shape and x.chunks == y.chunks
            if x.chunks:  # the stored bytes of each chunk
                for k in range(x.shape[0]):
                    z = (k,) + (0,) * (x.ndim - 1)
                    assert x.id.read_direct_chunk(z) == y.id.read_direct_chunk(z), (name, k)
            np.testing.assert_array_equal(x[()], y[()], err_msg=name)
        assert dict(f.attrs) == dict(g.attrs)


@pytest.mark.parametrize("fields, compression", [((), 1), (("velocity", "pressure"), 4), (("density",), None)])
def test_streamed_work_files_equal_the_files_written_at_once(tmp_path, fields, compression):
    data = frames()
    retire = {3: 5, COUNTS[0] + 2: 9}  # a fluid particle of each member
    exits, ref_exits = exit_record(), exit_record()
    got = setup(tmp_path, "stream", fields, compression)
    assert run_stream(got, data, exits, retire) == [0, 1]
    for k in range(T):  # the reference applies the exit record of the whole run
        retire_at(ref_exits, k, retire, data[0])
    ref = setup(tmp_path, "ref", fields, compression)
    reference(ref, data, ref_exits)
    for a, b in zip(got, ref):
        assert a.writer.path.exists() and not a.writer.tmp.exists()
        assert_same_files(a.writer.path, b.writer.path)
    with h5py.File(got[0].writer.path) as f:  # the retired particle sits at its crossing point from frame 5 on
        x = f["position"][()]
        assert f["retired_frame"][3] == 5 and (f["retired_frame"][()] >= 0).sum() == 1
        np.testing.assert_array_equal(x[5:, 3, 0], np.float32(-1.0 + 0.5))
        assert x[4, 3, 0] > 0.0


def test_a_member_aborted_mid_run_leaves_no_file_and_its_mate_is_complete(tmp_path):
    data = frames(1)
    got = setup(tmp_path, "stream")
    assert run_stream(got, data, abort=(1, 6)) == [0]
    assert not got[1].writer.path.exists() and not got[1].writer.tmp.exists()
    ref = setup(tmp_path, "ref")
    reference(ref[:1], data)
    assert_same_files(got[0].writer.path, ref[0].writer.path)


def test_a_writer_error_is_raised_in_the_stepping_thread_and_nothing_is_published(tmp_path):
    data = frames(2)
    got = setup(tmp_path, "stream")

    def broken(k0, encoded):
        raise OSError(28, "No space left on device")

    got[1].writer.put = broken
    with pytest.raises(OSError, match="No space left"):
        run_stream(got, data)
    assert list((tmp_path / "stream").iterdir()) == []  # nothing under a final name, no temporary left


def test_the_chunk_compressor_writes_the_bytes_of_the_hdf5_filters(tmp_path):
    a = frames(3)[0][:3]
    with h5py.File(tmp_path / "f.h5", "w") as f:
        d = f.create_dataset("x", a.shape, np.float32, chunks=(1,) + a.shape[1:], compression="gzip",
                             compression_opts=1, shuffle=True)
        d[...] = a
        for k in range(3):
            assert d.id.read_direct_chunk((k, 0, 0))[1] == layout.compress_chunk(a[k], 1)
